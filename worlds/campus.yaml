# An outdoor campus, 300 x 300 m: a 3 x 3 grid of roads (centre lines x, y = 20, 150, 280)
# around four blocks of buildings, tree-lined roads (trunks 8 m off each centre line) and a
# low fence at the border. GPS on, with a reception hole at the central crossing, a short
# outage window and rare multipath outliers.
description: outdoor campus, 300 x 300 m, buildings and trees, GPS on
gps_origin: {lat_deg: 47.3769, lon_deg: 8.5417, alt_m: 408.0}
geometry:
  walls:
    # the border fence
    - {start: [0, 0], end: [300, 0], height_m: 1.5, thickness_m: 0.1}
    - {start: [300, 0], end: [300, 300], height_m: 1.5, thickness_m: 0.1}
    - {start: [300, 300], end: [0, 300], height_m: 1.5, thickness_m: 0.1}
    - {start: [0, 300], end: [0, 0], height_m: 1.5, thickness_m: 0.1}
  boxes:
    # block A (x, y in 30..140)
    - {center: [60, 55], size_m: [40, 30], height_m: 15}
    - {center: [115, 50], size_m: [30, 20], height_m: 10}
    - {center: [110, 105], size_m: [40, 30], height_m: 20}
    # block B (x 160..270, y 30..140)
    - {center: [190, 60], size_m: [40, 40], height_m: 12}
    - {center: [245, 55], size_m: [25, 30], yaw_deg: 20, height_m: 8}
    - {center: [215, 115], size_m: [70, 20], height_m: 18}
    # block C (x 30..140, y 160..270)
    - {center: [60, 200], size_m: [30, 50], height_m: 25}
    - {center: [115, 190], size_m: [25, 25], yaw_deg: 15, height_m: 9}
    - {center: [95, 250], size_m: [60, 18], height_m: 12}
    # block D (x, y in 160..270)
    - {center: [250, 190], size_m: [20, 30], height_m: 10}
  polygons:
    - points: [[40, 90], [75, 90], [75, 100], [50, 100], [50, 130], [40, 130]]  # block A, L-shaped
      height_m: 10
    - points: [[170, 170], [230, 170], [230, 230], [215, 230], [215, 185], [185, 185], [185, 230], [170, 230]]
      height_m: 14  # block D, U-shaped
  cylinders:
    - {center: [85, 75], radius_m: 6, height_m: 6}  # block A, a round pavilion
    - {center: [250, 250], radius_m: 10, height_m: 30}  # block D, a tower
    # trees along the north-south roads, both sides, between the crossings
    - {center: [12, 38], radius_m: 0.35, height_m: 6, grid: {count: [2, 8], step_m: [16, 12]}}
    - {center: [12, 168], radius_m: 0.35, height_m: 6, grid: {count: [2, 8], step_m: [16, 12]}}
    - {center: [142, 38], radius_m: 0.35, height_m: 6, grid: {count: [2, 8], step_m: [16, 12]}}
    - {center: [142, 168], radius_m: 0.35, height_m: 6, grid: {count: [2, 8], step_m: [16, 12]}}
    - {center: [272, 38], radius_m: 0.35, height_m: 6, grid: {count: [2, 8], step_m: [16, 12]}}
    - {center: [272, 168], radius_m: 0.35, height_m: 6, grid: {count: [2, 8], step_m: [16, 12]}}
    # trees along the east-west roads
    - {center: [38, 12], radius_m: 0.35, height_m: 6, grid: {count: [8, 2], step_m: [12, 16]}}
    - {center: [168, 12], radius_m: 0.35, height_m: 6, grid: {count: [8, 2], step_m: [12, 16]}}
    - {center: [38, 142], radius_m: 0.35, height_m: 6, grid: {count: [8, 2], step_m: [12, 16]}}
    - {center: [168, 142], radius_m: 0.35, height_m: 6, grid: {count: [8, 2], step_m: [12, 16]}}
    - {center: [38, 272], radius_m: 0.35, height_m: 6, grid: {count: [8, 2], step_m: [12, 16]}}
    - {center: [168, 272], radius_m: 0.35, height_m: 6, grid: {count: [8, 2], step_m: [12, 16]}}
robot: {radius_m: 0.35, wheel_base_m: 0.5, max_speed_mps: 2.0, max_turn_rate_radps: 0.7, max_accel_mps2: 1.0}
lidar: {beams: 720, max_range_m: 80.0, range_noise_sigma_m: 0.02}
gps:
  enabled: true
  rate_hz: 1
  sigma_m: 2.0
  outage_zones: [{center: [150, 150], radius_m: 15}]
  outage_windows: [{start_s: 300, end_s: 330}]
  multipath_probability: 0.02
  multipath_magnitude_m: 15.0
routes:
  long_loop:
    description: >-
      about 1.5 km, 14 min: once around the campus back to the start (the long loop), then
      up the middle road to the central crossing, a full turn there, and out east and south
      to the south-east corner already visited
    start: [20, 20]
    segments:
      - {type: goto, to: [280, 20]}
      - {type: goto, to: [280, 280]}
      - {type: goto, to: [20, 280]}
      - {type: goto, to: [20, 20]}
      - {type: goto, to: [150, 20]}
      - {type: goto, to: [150, 150]}
      - {type: rotate, angle_deg: 360}
      - {type: goto, to: [280, 150]}
      - {type: goto, to: [280, 20]}
  short:
    description: about 90 s along the south road, a full turn, and back to the start
    start: [20, 20]
    segments:
      - {type: goto, to: [90, 20]}
      - {type: rotate, angle_deg: 360}
      - {type: goto, to: [20, 20]}
      - {type: rotate, angle_deg: 180}
  drift:
    description: >-
      about 5 min: once around block A (520 m) and on along the south road past the start,
      on a delivery robot's low-cost 2D lidar (25 m range, 1° resolution) and wheels whose
      radii differ by 0.2 %: along the roads it sees the fence, building faces parallel to
      the road and the trunks of the tree rows, and in the gaps nothing at all, where the
      odometry dead-reckons on the wheels and turns with them; the revisit past the start
      closes the loop
    start: [20, 20]
    # A low-cost lidar and wheels calibrated only for the mean distance (a tape measure):
    # their radii still differ by 0.2 % (UMBmark's E_d, 0.1-0.5 % on uncalibrated robots),
    # so dead reckoning turns 4 mrad per metre, always the same way. Where the 25 m lidar
    # sees fewer than 10 points (the open stretches between block A's faces and the tree
    # rows) the odometry follows the wheels and takes that turn: a systematic heading drift,
    # which the revisit's loop closures undo and the odometry alone cannot.
    sensors:
      lidar: {beams: 360, max_range_m: 25.0}
      wheel_odometry: {scale_error_left: -0.001, scale_error_right: 0.001}
    segments:
      - {type: goto, to: [150, 20]}
      - {type: goto, to: [150, 150]}
      - {type: goto, to: [20, 150]}
      - {type: goto, to: [20, 20]}
      - {type: goto, to: [90, 20]}
