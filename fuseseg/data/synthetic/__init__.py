"""Synthetic multi-modal street scenes: the embedded default data source when KITTI is absent.

A procedural street (:mod:`.scene`, :mod:`.objects`) made of analytic primitives (:mod:`.primitives`) is seen by
a simulated HDL-64E (:mod:`.raycast`) and by a camera with KITTI's calibration (:mod:`.render`); colour carries
class information that geometry does not (:mod:`.materials`, ``.notes/synthetic_readme.md``).
:class:`SyntheticScenes` (:mod:`.dataset`) turns it into samples of the common sample format.
"""

from fuseseg.data.synthetic.dataset import SyntheticConfig, SyntheticFrame, SyntheticScenes, kitti_calibration
from fuseseg.data.synthetic.raycast import LidarConfig
from fuseseg.data.synthetic.scene import SceneConfig

__all__ = ["LidarConfig", "SceneConfig", "SyntheticConfig", "SyntheticFrame", "SyntheticScenes", "kitti_calibration"]
