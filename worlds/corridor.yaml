# A featureless corridor: 2.4 m wide and 100 m long, smooth walls, nothing else. With the
# lidar's 12 m range the end walls are out of sight in the middle, so scan matching cannot
# tell how far the robot moved along the corridor (the degenerate case front-ends must
# detect). Indoors: no GPS.
description: straight featureless corridor, 100 x 2.4 m, no GPS
gps_origin: {lat_deg: 48.1351, lon_deg: 11.5820, alt_m: 520.0}
geometry:
  walls:
    - {start: [0, -1.3], end: [100, -1.3]}
    - {start: [0, 1.3], end: [100, 1.3]}
    - {start: [0, -1.3], end: [0, 1.3]}
    - {start: [100, -1.3], end: [100, 1.3]}
robot: {max_speed_mps: 1.2, max_turn_rate_radps: 0.7}
# an indoor 2D lidar: 12 m range, 0.5° resolution, 2 cm range noise
lidar: {beams: 720, max_range_m: 12.0, range_noise_sigma_m: 0.02}
gps: {enabled: false}
routes:
  through:
    description: about 40 s straight down the middle, out of sight of both end walls
    start: [35, 0]
    segments:
      - {type: goto, to: [80, 0]}
  there_and_back:
    description: 50 m out, a half turn on the spot, and back (two in-place rotations)
    start: [25, 0]
    segments:
      - {type: goto, to: [75, 0]}
      - {type: rotate, angle_deg: 180}
      - {type: goto, to: [25, 0]}
      - {type: rotate, angle_deg: -180}
