"""hmt: hierarchical multi-task end-to-end driving (Solomon & Charette)."""
__version__ = "0.1.0"

from .hookspecs import hookimpl  # noqa: F401  (plugins decorate their hooks with hmt_core.hookimpl)
