"""Motion maths and files: rotations, skeletons and forward kinematics, BVH, glTF, rigs, pictures."""
