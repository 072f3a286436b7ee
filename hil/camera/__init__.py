"""The end-effector's cameras in the HIL: frames rendered from the site's ground image (render.py), and the
procedural ground image of the example site (rubble.py)."""
