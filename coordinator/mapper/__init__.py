"""The live map of the site from the end-effector's camera frames (docs/mapping.md): frames georeferenced from the
estimated pose, orthorectified, registered and blended into a tiled mosaic (mapper.py, mosaic.py), written as a
GeoTIFF and XYZ web-Mercator tiles (export.py)."""
