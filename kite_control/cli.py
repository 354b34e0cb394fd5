"""Small helpers shared by the analysis and replay commands. ROS-free."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import NoReturn

from kite_plant.params import SettingsError


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (status 2):
    ``prog: argument --rate: invalid float value: 'x' (see --help)``."""

    def error(self, message: str) -> NoReturn:
        print(f'{self.prog}: {message} (see --help)', file=sys.stderr, flush=True)
        sys.exit(2)


def check_out_dir(field: str, path: str | os.PathLike[str]) -> Path:
    """An output folder: a folder or a path that can become one (no existing file on
    the way). Raises SettingsError naming ``field``."""
    p = Path(path)
    for part in (p, *p.parents):
        if part.exists() or part.is_symlink():
            if not part.is_dir():
                what = ('this one is an existing file' if part == p
                        else f'{str(part)!r} on its way is a file')
                raise SettingsError(field, str(path), f"a folder path ({what})")
            break
    return p


def check_out_file(field: str, path: str | os.PathLike[str]) -> Path:
    """An output file: not a folder, and no existing file among its parent folders."""
    p = Path(path)
    if p.is_dir():
        raise SettingsError(field, str(path), "a file path (this one is a folder)")
    check_out_dir(field, p.parent)
    return p
