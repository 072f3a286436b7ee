"""The robot and its site: robot file, kinematics, statics, workspace, site frame, geodesy."""
