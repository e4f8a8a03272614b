"""Tests of the tools under tools/."""

from __future__ import annotations

import importlib
import sys
from types import ModuleType

from tests.busutil import REPO_ROOT


def tool_module(name: str) -> ModuleType:
    """A module of tools/ (not a package), imported as its neighbours import it."""
    tools = str(REPO_ROOT / "tools")
    if tools not in sys.path:
        sys.path.append(tools)  # the tool's directory: vcan_uml imports vcan_vm, its neighbour
    return importlib.import_module(name)
