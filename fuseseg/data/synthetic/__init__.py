"""Synthetic multi-modal street scenes: the embedded default data source when KITTI is absent.

A procedural street (:mod:`.scene`, :mod:`.objects`) made of analytic primitives (:mod:`.primitives`) is seen by
a simulated HDL-64E (:mod:`.raycast`) and by a camera with KITTI's calibration (:mod:`.render`).
:class:`SyntheticScenes` (:mod:`.dataset`) turns each scene into a sample of the common sample format, through the
same ``fuseseg_geo`` path as a KITTI frame, plus the true camera visibility of every point.

Design: colour carries information that geometry does not.
    Mannequins (background) are built by the same body builder as pedestrians, from the same random
    distribution, with the same LiDAR reflectance distribution and placement; only their colour differs (one pale
    plastic colour against muted clothes and skin-coloured heads). Cyclists ride on the same bodies, in
    high-visibility jackets and bright helmets, on bicycles of thin tubes and spoked tyre rings that the LiDAR
    mostly misses; half of the parked bicycles (background) stand right beside a pedestrian or mannequin. All
    person-shaped objects share one placement distribution. For the LiDAR, pedestrians and mannequins are the
    same random object and cyclists nearly so; for the camera they are easy to tell apart. A LiDAR-only model
    must therefore confuse them, a model fusing RGB need not. :mod:`.probe` measures this without a network
    (leave-one-out 5-NN on per-object features, 279 objects: LiDAR-only 0.53, colour 0.98), and a test keeps it.
"""

from fuseseg.data.synthetic.dataset import SyntheticConfig, SyntheticFrame, SyntheticScenes, kitti_calibration
from fuseseg.data.synthetic.raycast import LidarConfig
from fuseseg.data.synthetic.scene import SceneConfig

__all__ = ["LidarConfig", "SceneConfig", "SyntheticConfig", "SyntheticFrame", "SyntheticScenes", "kitti_calibration"]
