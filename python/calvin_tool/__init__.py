"""calvin_tool: the training side of calvin-tool.

`calvin-tool windows/stats/split` write training-ready outputs; this package reads them:
calvin_tool.data (numpy, memmapped), calvin_tool.torch (DataLoader; needs torch) and the reference
blind-robot backend, `python -m calvin_tool.blind_robot pretrain|probe|fewshot` (docs/training.md).
"""

from .data import EPS, ArgumentError, FewShot, Frames, OutputError, Windows

try:
    from importlib.metadata import version as _version

    __version__ = _version("calvin-tool")
except Exception:  # run from a source checkout without installing
    __version__ = "0+unknown"

__all__ = ["Windows", "FewShot", "Frames", "OutputError", "ArgumentError", "EPS", "__version__"]
