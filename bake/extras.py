"""Optional features and the pip extras that install them: an import of an optional library that fails is
one BakeError line naming the extra (exit 2), not a traceback."""
from __future__ import annotations

import importlib

from .files import BakeError

#: The extra that installs each optional import (pyproject.toml's optional-dependencies).
EXTRAS = {"moderngl": "gpu", "moderngl_window": "preview", "watchdog": "preview", "matplotlib": "study",
          "distributed": "farm"}


def require(module: str, what: str) -> None:
    """Raise BakeError ("`what` needs `module` ...: pip install 'conviction-bake[extra]'") when `module`
    cannot be imported. The caller then imports it with a plain import statement, which the code versions
    see (`bake.versions`: the library's version enters the versions of the code that uses it)."""
    try:
        importlib.import_module(module)
    except ImportError as e:
        top = module.split(".")[0]
        extra = EXTRAS[top]
        raise BakeError(f"{what} needs {top} ({e.name or top} is not installed): "
                        f"pip install 'conviction-bake[{extra}]'") from None
