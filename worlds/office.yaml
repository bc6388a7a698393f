# An office floor, 40 x 30 m: a 6 m wide east-west corridor (y 12..18) with pillars, four
# rooms on each side entered by 1.3 m doors (door centres at x = 5, 15, 25, 35), each room
# furnished differently so that places can be told apart. Indoors: no GPS.
description: office floor, rooms and corridor, 40 x 30 m, no GPS
gps_origin: {lat_deg: 48.1351, lon_deg: 11.5820, alt_m: 520.0}
geometry:
  walls:
    # outer shell
    - {start: [0, 0], end: [40, 0]}
    - {start: [40, 0], end: [40, 30]}
    - {start: [40, 30], end: [0, 30]}
    - {start: [0, 30], end: [0, 0]}
    # south side of the corridor, doors at x = 5, 15, 25, 35
    - {start: [0, 12], end: [4.25, 12]}
    - {start: [5.75, 12], end: [14.25, 12]}
    - {start: [15.75, 12], end: [24.25, 12]}
    - {start: [25.75, 12], end: [34.25, 12]}
    - {start: [35.75, 12], end: [40, 12]}
    # north side of the corridor
    - {start: [0, 18], end: [4.25, 18]}
    - {start: [5.75, 18], end: [14.25, 18]}
    - {start: [15.75, 18], end: [24.25, 18]}
    - {start: [25.75, 18], end: [34.25, 18]}
    - {start: [35.75, 18], end: [40, 18]}
    # room partitions
    - {start: [10, 0], end: [10, 12]}
    - {start: [20, 0], end: [20, 12]}
    - {start: [30, 0], end: [30, 12]}
    - {start: [10, 18], end: [10, 30]}
    - {start: [20, 18], end: [20, 30]}
    - {start: [30, 18], end: [30, 30]}
  cylinders:
    # corridor pillars, along both corridor walls
    - {center: [8, 13.0], radius_m: 0.25, grid: {count: [4, 2], step_m: [8, 4.0]}}
  boxes:
    # south room 0 (x 0..10): desks in a row along the west wall
    - {center: [1.0, 3.0], size_m: [0.8, 1.6], grid: {count: [1, 3], step_m: [0, 2.6]}}
    # south room 1 (x 10..20): a meeting table and a cabinet
    - {center: [12.5, 4.0], size_m: [2.4, 1.2], height_m: 0.8}
    - {center: [19.3, 9.0], size_m: [0.6, 2.0]}
    # south room 2 (x 20..30): two rotated desks
    - {center: [22.5, 3.0], size_m: [1.6, 0.8], yaw_deg: 30}
    - {center: [28.0, 8.5], size_m: [1.6, 0.8], yaw_deg: -20}
    # north room 0: a sofa
    - {center: [8.0, 27.5], size_m: [2.0, 0.9]}
    # north room 1: shelving along the north wall
    - {center: [11.5, 29.3], size_m: [1.2, 0.5], grid: {count: [3, 1], step_m: [1.6, 0]}}
    # north room 3: a large desk
    - {center: [37.5, 22.0], size_m: [1.0, 3.0]}
  polygons:
    # north room 2: an L-shaped counter
    - points: [[21, 25], [22.5, 25], [22.5, 28], [26, 28], [26, 29.5], [21, 29.5]]
      height_m: 1.0
  # south room 3 (x 30..40) is left empty on purpose: a room with little inside
robot: {radius_m: 0.3, wheel_base_m: 0.4, max_speed_mps: 1.2, max_turn_rate_radps: 0.7}
# an indoor 2D lidar of the RPLidar A2 class: 12 m range, 0.5° resolution, 10 Hz, 3 cm noise.
# (With 30 m the lidar saw the whole floor from the corridor and KISS-ICP's local map held all
# of it: odometry turned into map localisation and did not drift, leaving loop closure no work.)
lidar: {beams: 720, fov_deg: 360, min_range_m: 0.15, max_range_m: 12.0, range_noise_sigma_m: 0.03, rate_hz: 10}
gps: {enabled: false}
routes:
  loop:
    description: >-
      about 115 s, a loop: east along the corridor's south lane, into a south room and a full
      turn there, on to the east end, back west along the north lane with a visit to a north
      room and a half turn there, and over the start again (90° turns on the spot at the
      corners)
    start: [5, 14]
    heading_deg: 0
    segments:
      - {type: goto, to: [25, 14]}
      - {type: goto, to: [25, 8]}
      - {type: rotate, angle_deg: 360}
      - {type: goto, to: [25, 14]}
      - {type: goto, to: [31, 14]}
      - {type: goto, to: [31, 16]}
      - {type: goto, to: [15, 16]}
      - {type: goto, to: [15, 21]}
      - {type: rotate, angle_deg: 180}
      - {type: goto, to: [15, 16]}
      - {type: goto, to: [5, 16]}
      - {type: goto, to: [5, 14]}
      - {type: goto, to: [8, 14]}
  tour:
    description: >-
      about 5 min: every door on both sides, turns in rooms, the corridor driven twice
    start: [3, 15]
    heading_deg: 0
    segments:
      - {type: goto, to: [5, 15]}
      - {type: goto, to: [5, 24]}
      - {type: rotate, angle_deg: -270}
      - {type: goto, to: [5, 15]}
      - {type: goto, to: [15, 15]}
      - {type: goto, to: [15, 6]}
      - {type: rotate, angle_deg: 180}
      - {type: goto, to: [15, 15]}
      - {type: goto, to: [25, 15]}
      - {type: goto, to: [25, 24]}
      - {type: wait, seconds: 2}
      - {type: goto, to: [25, 15]}
      - {type: goto, to: [35, 15]}
      - {type: goto, to: [35, 6]}
      - {type: rotate, angle_deg: 360}
      - {type: goto, to: [35, 15]}
      - {type: goto, to: [35, 24]}
      - {type: goto, to: [35, 15]}
      - {type: repeat, times: 2, segments: [{type: goto, to: [3, 15]}, {type: goto, to: [36, 15]}]}
      - {type: goto, to: [3, 15]}
  corridor:
    description: east and back along the corridor only (the least structured route here)
    start: [3, 15]
    segments:
      - {type: goto, to: [37, 15]}
      - {type: rotate, angle_deg: 180}
      - {type: goto, to: [3, 15]}
