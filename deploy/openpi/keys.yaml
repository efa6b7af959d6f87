# Key map of `sparc server --policy openpi:HOST:PORT --policy-options key_map=THIS_FILE`:
# where each part of a decoded observation goes in the observation dict that the
# openpi policy server receives, and where its reply holds the action chunk.
# Every key is optional; these are the defaults (server/policy/openpi.py, KeyMap).

# camera (a name in --cameras) -> key of its HxWx3 uint8 frame. Only the cameras
# listed here are sent; the policy reads them, so they must be in --cameras.
images:
  agentview: observation/image
  robot0_eye_in_hand: observation/wrist_image
  sideview: observation/side_image
# the robot state, float32 (eef position 3, eef quaternion 4, gripper joints 2)
state: observation/state
# the language instruction, a string
prompt: prompt
# the reply's action array: (chunk, 7) OSC pose deltas + gripper, as the robot executes
actions: actions
# side of the black probe frames sent once at start-up to check the reply's shape
image_size: 128
