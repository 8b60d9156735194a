"""The IRB120 in Drake: kinematics, motion planning and the simulated cell (issue 7)."""
