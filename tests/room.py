"""A box room for the LIDAR and Velodyne tests: six 1 m slabs around a sensor, with analytic inner faces.

A helper module (not a test module): ``tests/`` is on ``sys.path``, so the tests import it by name.
"""
from __future__ import annotations

import numpy as np

from sim.scene import Scene, boxes_to_mesh

ROOM_LO = np.array([-20.0, -15.0, -12.0])     # inner faces of the room, NED
ROOM_HI = np.array([20.0, 25.0, 8.0])
SENSOR = np.array([1.0, 2.0, 0.5])


def room_scene(lo=ROOM_LO, hi=ROOM_HI, wall=1.0) -> Scene:
    """Six 1 m slabs whose inner faces are the planes north/east/down = lo and hi."""
    a, b = lo - wall, hi + wall
    slabs = [((a[0], a[1], a[2]), (lo[0], b[1], b[2])), ((hi[0], a[1], a[2]), (b[0], b[1], b[2])),
             ((lo[0], a[1], a[2]), (hi[0], lo[1], b[2])), ((lo[0], hi[1], a[2]), (hi[0], b[1], b[2])),
             ((lo[0], lo[1], a[2]), (hi[0], hi[1], lo[2])), ((lo[0], lo[1], hi[2]), (hi[0], hi[1], b[2]))]
    boxes = np.array(slabs, dtype=float)
    v, t, tb = boxes_to_mesh(boxes, np.ones(len(boxes), bool))
    return Scene(v, t, "room", labels=tb, parts=[f"slab {i}" for i in range(6)], boxes=boxes,
                 box_labels=np.arange(6, dtype=np.int32), tri_box=tb)
