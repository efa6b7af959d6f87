# /etc/sparc/edge.yaml: options of `sparc edge` (see `sparc edge --help`).
robot: robot0
cameras: [agentview, robot0_eye_in_hand, sideview]
codec: hyperprior
image_height: 128
image_width: 128
zenoh:
  mode: peer
  listen: [tcp/0.0.0.0:7447]      # the GPU server connects here
