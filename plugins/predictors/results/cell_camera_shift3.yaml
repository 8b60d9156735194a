# The simulated cell with its camera 3 mm off in x (a calibration error): the job folders were
# rendered with the true camera, so the pipeline sees the scene through a wrong extrinsic.
# The embedded default: the simulated cell. The synthetic camera renders the demo and
# the scene; the IRB120 is simulated in Drake. Units: metres and degrees as named.
name: simulated-irb120

camera:
  # 640x640 top-down, 45 cm above the table (paper 4.2). fx = fy from a 69 degree
  # horizontal field of view, like a RealSense D435's colour stream.
  intrinsics: {width: 640, height: 640, fx: 466.0, fy: 466.0, cx: 320.0, cy: 320.0}
  # Camera frame in the robot base frame: 45 cm above the table top, looking straight
  # down (x right, y down in the image); image up points away from the robot.
  pose: {xyz: [0.403, 0.0, 0.45], rpy_deg: [180.0, 0.0, -90.0]}
  depth_unit_m: 0.001

table:
  height: 0.0          # the table top is the robot base's z = 0 plane
  centre: [0.40, 0.0]
  size: [0.60, 0.80]

workspace:
  x: [0.15, 0.62]
  y: [-0.35, 0.35]
  z: [0.0, 0.60]

robot:
  model: irb120
  speed_scale: 0.5
  home_deg: [0, 0, 0, 0, 90, 0]
  tool: {kind: suction, tcp_offset: [0.0, 0.0, 0.10]}

classes:
  square: dragged
  round: dragged
  flower: dragged
  pentagon: dragged
  hexagon: dragged
  letter_g: dragged
  letter_e: dragged
  letter_a: dragged
  white_container: base
  black_container: base

stages:
  demo_source: {use: synthetic}
  scene_source: {use: synthetic}
  classifier: {use: vcm}
  # The classical detector: the learned one is not yet trained to its targets (issue 5).
  detector: {use: opencv}
  predictor: {use: grounded}
  planner: {use: drake}
  # dynamic: the discrete-time Drake simulation (1 ms steps, ~1 s per pick-and-place);
  # kinematic: playback, ~100 times faster, final poses within 0.3 mm of dynamic's
  backend: {use: drake_sim, settings: {mode: dynamic}}

jobs:
  confirm_before_execute: false
  min_task_confidence: 0.6
  inbox_settle_s: 2.0
  detect_beside_classify: true
