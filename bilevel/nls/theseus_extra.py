"""theseus-ai, the optional extra behind :class:`~bilevel.nls.theseus_layer.NLSLayer`: its
import, and the error that names the install command where it is missing (``import
bilevel`` never needs it)."""

from __future__ import annotations

import warnings
from typing import Any

INSTALL_COMMAND = "bash scripts/install_theseus.sh"


class TheseusNotInstalled(ImportError):
    """theseus-ai (the optional extra behind
    :class:`~bilevel.nls.theseus_layer.NLSLayer`) is not importable."""


def require_theseus() -> Any:
    """Import theseus (silencing its warning about the optional CHOLMOD solver) or raise
    :class:`TheseusNotInstalled` naming the install command."""
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*skparse.*")
            import theseus
    except ImportError as exc:
        raise TheseusNotInstalled(
            f"the theseus backend (bilevel.NLSLayer) needs theseus-ai, which cannot be "
            f"imported here ({exc}). Install it into the project's venv with "
            f"`{INSTALL_COMMAND}` (torch first, then theseus-ai==0.2.3 with "
            f"--no-build-isolation --no-deps and its pure-python dependencies; "
            f"see docs/install.md)."
        ) from exc
    return theseus


def theseus_available() -> bool:
    try:
        require_theseus()
    except TheseusNotInstalled:
        return False
    return True
