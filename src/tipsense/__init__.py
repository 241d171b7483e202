"""tipsense: camera-based proprioception for soft robotic fingers.

The pipeline (see docs/architecture.md): simulate or record -> prepare -> train -> evaluate ->
export -> run live. Each stage is one CLI verb and one module.
"""

__version__ = "0.1.0"
