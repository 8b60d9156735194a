# Template for a real IRB120 cell: RealSense D435 above the table, RAPID socket backend.
# Copy to /etc/mlmd/cell.yaml and fill in your cell's calibration:
#   mlmd calibrate intrinsics ...   writes camera.intrinsics (and its reprojection error)
#   mlmd calibrate extrinsics ...   writes camera.pose (and its reprojection error)
name: irb120-cell-1

camera:
  # Replace with your camera's calibration (mlmd calibrate intrinsics). A D435's colour
  # stream has no 640x640 mode; 640x480 is the nearest to the paper's frames.
  intrinsics: {width: 640, height: 480, fx: 615.0, fy: 615.0, cx: 320.0, cy: 240.0}
  pose: {xyz: [0.40, 0.0, 0.45], rpy_deg: [180.0, 0.0, -90.0]}
  depth_unit_m: 0.001

table:
  height: 0.0
  centre: [0.40, 0.0]
  size: [0.60, 0.80]

# The tool centre point must stay inside this box; set it to your fence and fixtures.
workspace:
  x: [0.15, 0.62]
  y: [-0.35, 0.35]
  z: [0.0, 0.60]

robot:
  model: irb120
  speed_scale: 0.25          # start slow on a new cell
  home_deg: [0, 0, 0, 0, 90, 0]
  tool: {kind: suction, tcp_offset: [0.0, 0.0, 0.10]}

stages:
  demo_source: {use: realsense, settings: {record_s: 10, fps: 30}}
  scene_source: {use: realsense}
  classifier: {use: vcm}
  detector: {use: learned}
  # parts of one class put into one container are stacked at its centre up to
  # stack_height_m (0.1); 0 sets them side by side (parts that do not stack flat)
  predictor: {use: grounded, settings: {stack_height_m: 0.1}}
  planner: {use: drake}
  backend:
    use: rapid
    settings: {host: 192.168.125.1, port: 11000, heartbeat_s: 0.5}

jobs:
  confirm_before_execute: true   # an operator confirms every plan before the robot moves
  min_task_confidence: 0.8
  inbox_settle_s: 2.0
  # the scene is captured and detected while the classifier runs; false if the camera's
  # driver must be called from one thread only, or to time each stage on its own
  detect_beside_classify: true

daemon:
  inbox: inbox
  control_socket: control.sock
