"""The shared vocabulary every layer uses: deformation labels, keypoint order, joint layout,
camera intrinsics, seeds and the error base class. Imports nothing else from dexknot."""
