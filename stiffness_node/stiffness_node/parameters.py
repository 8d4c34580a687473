"""Regenerate this package's parameter files, ``config/<node>.yaml``, from the nodes' config dataclasses::

    .venv/bin/python -m stiffness_node.parameters

The declaration and YAML machinery is :mod:`iiwa_common.parameters`.
"""

from __future__ import annotations

from pathlib import Path

#: stiffness_node/config, where the generated parameter files live (installed by setup.py).
CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"


def _write_config_files() -> None:
    """Regenerate config/*.yaml of the nodes of this package from their config dataclasses."""
    import importlib

    # by name: the nodes import rclpy, and the type check of this core should not follow them
    for module in (
        importlib.import_module(f"{__package__}.{name}")
        for name in ("perturbation_node", "recorder_node")
    ):
        path = CONFIG_DIR / f"{module.NODE_NAME}.yaml"
        path.write_text(module.config_yaml())
        print(f"wrote {path}")


if __name__ == "__main__":
    _write_config_files()
