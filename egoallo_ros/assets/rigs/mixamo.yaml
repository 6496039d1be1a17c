# Mixamo (Adobe) characters exported as BVH: mixamorig:Hips, mixamorig:LeftUpLeg, ...
# (any namespace prefix; the cgspeed CMU conversion uses the same names without one),
# centimetres, Y up, zero pose a T-pose with world-aligned joint frames.
name: mixamo
unit: cm
up: y
rest_pose: zero
fit: limbs
strip_namespace: true
joints:
  pelvis: Hips
  left_hip: LeftUpLeg
  right_hip: RightUpLeg
  spine1: Spine
  left_knee: LeftLeg
  right_knee: RightLeg
  spine2: Spine1
  left_ankle: LeftFoot
  right_ankle: RightFoot
  spine3: Spine2
  left_foot: LeftToeBase
  right_foot: RightToeBase
  neck: Neck
  left_collar: LeftShoulder
  right_collar: RightShoulder
  head: Head
  left_shoulder: LeftArm
  right_shoulder: RightArm
  left_elbow: LeftForeArm
  right_elbow: RightForeArm
  left_wrist: LeftHand
  right_wrist: RightHand
