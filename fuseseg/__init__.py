"""fuseseg: FuseSeg (Krispel et al., WACV 2020) on top of fuseseg_geo."""

from fuseseg_geo import __version__

__all__ = ["__version__"]
