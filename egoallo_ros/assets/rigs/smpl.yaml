# A skeleton named like the SMPL / SMPL-H body model itself (what `egoallo export --format bvh`
# writes, and the SMPL joint names other tools use: Pelvis, L_Hip, ...), metres, Y up, zero
# pose the model's rest T-pose. Its bones are the body model's own, so beta is fitted to all
# of them.
name: smpl
unit: m
up: y
rest_pose: zero
fit: all
joints:
  pelvis: [pelvis, Pelvis]
  left_hip: [left_hip, L_Hip]
  right_hip: [right_hip, R_Hip]
  spine1: [spine1, Spine1]
  left_knee: [left_knee, L_Knee]
  right_knee: [right_knee, R_Knee]
  spine2: [spine2, Spine2]
  left_ankle: [left_ankle, L_Ankle]
  right_ankle: [right_ankle, R_Ankle]
  spine3: [spine3, Spine3]
  left_foot: [left_foot, L_Foot]
  right_foot: [right_foot, R_Foot]
  neck: [neck, Neck]
  left_collar: [left_collar, L_Collar]
  right_collar: [right_collar, R_Collar]
  head: [head, Head]
  left_shoulder: [left_shoulder, L_Shoulder]
  right_shoulder: [right_shoulder, R_Shoulder]
  left_elbow: [left_elbow, L_Elbow]
  right_elbow: [right_elbow, R_Elbow]
  left_wrist: [left_wrist, L_Wrist]
  right_wrist: [right_wrist, R_Wrist]
