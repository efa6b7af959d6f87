# /etc/sparc/server.yaml: options of `sparc server` (see `sparc server --help`).
robot: robot0
codec: hyperprior
device: cuda
zenoh:
  mode: peer
  connect: [tcp/ROBOT_IP:7447]    # the robot's edge
