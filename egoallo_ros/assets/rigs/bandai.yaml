# Bandai-Namco-Research-Motiondataset (22 joints, centimetres, Y up).
# Its zero-rotation pose is not a T-pose (every bone lies along its parent's local X), so the
# rest frames are the table below: voted over every 20th clip of both datasets with
# `motion.retarget.calibrate_rest_axes` (majority 0.99-1.0 for torso, legs and feet; 0.6-0.76
# for the arms, whose twist varies with the motion, hence one pooled table, not a per-clip vote).
name: bandai
unit: cm
up: y
rest_pose: vote
fit: limbs
joints:
  pelvis: Hips
  left_hip: UpperLeg_L
  right_hip: UpperLeg_R
  spine1: Spine
  left_knee: LowerLeg_L
  right_knee: LowerLeg_R
  left_ankle: Foot_L
  right_ankle: Foot_R
  spine3: Chest
  left_foot: Toes_L
  right_foot: Toes_R
  neck: Neck
  left_collar: Shoulder_L
  right_collar: Shoulder_R
  head: Head
  left_shoulder: UpperArm_L
  right_shoulder: UpperArm_R
  left_elbow: LowerArm_L
  right_elbow: LowerArm_R
  left_wrist: Hand_L
  right_wrist: Hand_R
# Torso: X up, Y forward, Z left; legs: X down; feet: X forward; left arm: the identity,
# right arm: X along +X with Y, Z flipped (the rig mirrors the right side).
rest_axes:
  Hips: "+Y-X+Z"
  Spine: "+Y+Z+X"
  Chest: "+Y+Z+X"
  Neck: "+Y+Z+X"
  Head: "+Y+Z+X"
  UpperLeg_L: "-Y+X+Z"
  LowerLeg_L: "-Y+X+Z"
  UpperLeg_R: "+Y+X-Z"
  LowerLeg_R: "+Y+X-Z"
  Foot_L: "+Z+X+Y"
  Toes_L: "+Z+X+Y"
  Foot_R: "-Z+X-Y"
  Toes_R: "-Z+X-Y"
  Shoulder_L: "+X+Y+Z"
  UpperArm_L: "+X+Y+Z"
  LowerArm_L: "+X+Y+Z"
  Hand_L: "+X+Y+Z"
  Shoulder_R: "+X-Y-Z"
  UpperArm_R: "+X-Y-Z"
  LowerArm_R: "+X-Y-Z"
  Hand_R: "+X-Y-Z"
# Median over the static-foot frames (both joints < 3 mm/frame) of every 40th clip: 39.6
# degrees (quartiles 36.9, 39.6; the clips are post-processed to one stance). The Bandai toe
# joint sits much lower relative to the ankle than the body model's, so the feet are aligned
# flat-to-flat instead of bone-to-bone.
flat_foot_pitch_deg:
  Foot_L: 39.6
  Foot_R: 39.6
