# A warehouse hall, 60 x 40 m: eleven rows of identical shelving modules (1.2 x 2.4 m,
# 0.1 m apart) running north-south, with 2.8 m aisles between them (aisle centres at
# x = 10, 14, ..., 46) and 6 m cross aisles at both ends. Every aisle looks like every other:
# the classic trap for loop closure. A few distinct objects near the hall's corners and
# the loading docks are the only reliable landmarks. Indoors: no GPS.
description: warehouse, long aisles of repeated shelving, 60 x 40 m, no GPS
gps_origin: {lat_deg: 51.2277, lon_deg: 6.7735, alt_m: 38.0}
geometry:
  walls:
    - {start: [0, 0], end: [60, 0], height_m: 8}
    - {start: [60, 0], end: [60, 40], height_m: 8}
    - {start: [60, 40], end: [0, 40], height_m: 8}
    - {start: [0, 40], end: [0, 0], height_m: 8}
  boxes:
    # the shelving: 11 rows x 11 modules
    - {center: [8, 7.3], size_m: [1.2, 2.4], height_m: 5, grid: {count: [11, 11], step_m: [4, 2.5]}}
    # loading docks along the south wall
    - {center: [20, 0.6], size_m: [3.0, 1.0], height_m: 1.2, grid: {count: [3, 1], step_m: [8, 0]}}
    # an office container in the north-east corner and pallets in the north-west one
    - {center: [56, 37], size_m: [6, 4], height_m: 3}
    - {center: [2.0, 36.0], size_m: [1.2, 1.0], height_m: 1.0}
    - {center: [2.0, 33.5], size_m: [1.2, 1.0], height_m: 1.0, yaw_deg: 15}
  cylinders:
    # building columns along the west and east walls
    - {center: [0.6, 10], radius_m: 0.3, height_m: 8, grid: {count: [2, 3], step_m: [58.8, 10]}}
robot: {radius_m: 0.3, wheel_base_m: 0.4, max_speed_mps: 1.5, max_turn_rate_radps: 0.7}
# an indoor 2D lidar: 12 m range, 0.5° resolution, 2 cm range noise (30 m, unrealistic
# indoors, saw most of the hall at once)
lidar: {beams: 720, max_range_m: 12.0, range_noise_sigma_m: 0.02}
gps: {enabled: false}
routes:
  aisles:
    description: >-
      about 3 min: up one aisle, down another, a full turn, and the first aisle again
    start: [4, 3]
    segments:
      - {type: goto, to: [10, 3]}
      - {type: goto, to: [10, 37]}
      - {type: goto, to: [22, 37]}
      - {type: goto, to: [22, 3]}
      - {type: rotate, angle_deg: 360}
      - {type: goto, to: [10, 3]}
      - {type: goto, to: [10, 37]}
      - {type: goto, to: [4, 37]}
      - {type: goto, to: [4, 3]}
  short:
    description: about 1 min into one aisle, a half turn and back out
    start: [4, 3]
    segments:
      - {type: goto, to: [14, 3]}
      - {type: goto, to: [14, 20]}
      - {type: rotate, angle_deg: 180}
      - {type: goto, to: [14, 3]}
      - {type: rotate, angle_deg: 90}
      - {type: goto, to: [4, 3]}
  drift:
    description: >-
      about 6 min: three clockwise patrols of the hall's perimeter cross aisles, every turn a
      right turn: the shelving is always on the robot's right and the outer wall on its
      left, so the odometry's heading bias on that one-sided view adds up leg after leg
      instead of cancelling as on routes that drive each aisle both ways; the second and
      third patrols revisit the first
    start: [4, 3]
    segments:
      - type: repeat
        times: 3
        segments:
          - {type: goto, to: [4, 37]}
          - {type: goto, to: [51, 37]}
          - {type: goto, to: [51, 3]}
          - {type: goto, to: [4, 3]}
