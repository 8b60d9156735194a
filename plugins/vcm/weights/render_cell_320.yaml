# The embedded simulated cell with its camera rendered at half size (320x320), used only
# to render the VCM's training and test demos faster, and to read their objects (below);
# see manifest.json.
# The embedded default: the simulated cell. The synthetic camera renders the demo and
# the scene; the IRB120 is simulated in Drake. Units: metres and degrees as named.
name: simulated-irb120

camera:
  # 640x640 top-down, 45 cm above the table (paper 4.2). fx = fy from a 69 degree
  # horizontal field of view, like a RealSense D435's colour stream.
  intrinsics: {width: 320, height: 320, fx: 233.0, fy: 233.0, cx: 160.0, cy: 160.0}
  # Camera frame in the robot base frame: 45 cm above the table top, looking straight
  # down (x right, y down in the image); image up points away from the robot.
  pose: {xyz: [0.40, 0.0, 0.45], rpy_deg: [180.0, 0.0, -90.0]}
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
  # the learned detector: the shipped vcm files' objects heads were fitted on its readings
  # of these renders (mlmd train vcm --cell this file; see plugins/vcm/README.md, session
  # 22); the embedded cell detects with opencv at 640 px
  detector: {use: learned}
  predictor: {use: grounded}
  planner: {use: drake}
  backend: {use: drake_sim}

jobs:
  confirm_before_execute: false
  min_task_confidence: 0.6
  inbox_settle_s: 2.0
