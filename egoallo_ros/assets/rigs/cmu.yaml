# The common CMU BVH conversion of the CMU Graphics Lab Motion Capture Database (Hips,
# LHipJoint, LeftHip, LeftKnee, ..., LeftCollar, LeftShoulder, ..., lhand), in the ASF unit
# (1/0.45 inch) or rescaled to cm by some converters, hence unit auto. Zero pose: a T-pose
# with world-aligned joint frames.
name: cmu
unit: auto
up: y
rest_pose: zero
fit: limbs
joints:
  pelvis: Hips
  left_hip: LeftHip
  right_hip: RightHip
  spine1: LowerBack
  left_knee: LeftKnee
  right_knee: RightKnee
  spine2: Spine
  left_ankle: LeftAnkle
  right_ankle: RightAnkle
  spine3: Spine1
  left_foot: LeftToe
  right_foot: RightToe
  neck: Neck
  left_collar: LeftCollar
  right_collar: RightCollar
  head: Head
  left_shoulder: LeftShoulder
  right_shoulder: RightShoulder
  left_elbow: LeftElbow
  right_elbow: RightElbow
  left_wrist: [LeftWrist, lhand]
  right_wrist: [RightWrist, rhand]
