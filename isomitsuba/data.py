"""Where volume files are found.

A relative ``filename`` in a scene is resolved like any Mitsuba file (the scene's folder
and the file resolver's search path). The BrainSmall data set is also looked up where
``make setup`` puts it (``data/`` in the repository, or ``$ISOMITSUBA_DATA``) and where
Debian's ``libvolpack1-dev`` installs it.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_DATA = Path(__file__).resolve().parent.parent / "data"
DEBIAN_EXAMPLES = Path("/usr/share/doc/libvolpack1-dev/examples")


def search_path() -> list[Path]:
    """Folders searched for data files after Mitsuba's own file resolver."""
    extra = [Path(p) for p in os.environ.get("ISOMITSUBA_DATA", "").split(os.pathsep) if p]
    return extra + [REPO_DATA, DEBIAN_EXAMPLES]


def resolve_data_file(filename: str) -> str:
    """Absolute path of ``filename``; raises FileNotFoundError naming where it looked."""
    path = Path(filename)
    if path.is_absolute():
        if path.exists():
            return str(path)
        raise FileNotFoundError(f"volume file not found: {path}")
    tried = []
    try:
        import mitsuba as mi
        resolved = Path(str(mi.file_resolver().resolve(str(path))))
        if resolved.exists():
            return str(resolved)
        tried.append("the Mitsuba file resolver")
    except (ImportError, AttributeError):
        pass
    for folder in search_path():
        if (folder / path).exists():
            return str(folder / path)
        tried.append(str(folder))
    hint = (" (BrainSmall ships in Debian's libvolpack1-dev; `make setup` installs it)"
            if path.name == "brainsmall.den" else "")
    raise FileNotFoundError(f"volume file {filename!r} not found; looked in {', '.join(tried)}{hint}")


def brainsmall_path() -> str:
    """Path of the VolPack BrainSmall MRI head (128 x 128 x 84, 8-bit)."""
    return resolve_data_file("brainsmall.den")
