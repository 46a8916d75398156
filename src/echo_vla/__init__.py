"""echo-vla: ECHO, a continuous hierarchical long-term memory for Vision-Language-Action policies."""

__version__ = "0.1.0"
