"""The dual-arm dexterous robot's kinematic model (MJCF built in ``model``), shared by the
simulated world and by perception's self-filter on the real robot (MuJoCo as kinematics only).
The joint order and limits are in :mod:`dexknot.core.joints`."""
