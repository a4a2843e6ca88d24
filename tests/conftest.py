"""Shared test set-up."""

import os

# Headless rendering: OSMesa on CPU machines (Debian's libosmesa6); set before mujoco loads.
os.environ.setdefault("MUJOCO_GL", "osmesa")
