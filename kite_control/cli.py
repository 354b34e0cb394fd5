"""Small helpers shared by the analysis and replay commands. ROS-free."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (status 2):
    ``prog: argument --rate: invalid float value: 'x' (see --help)``."""

    def error(self, message: str) -> NoReturn:
        print(f'{self.prog}: {message} (see --help)', file=sys.stderr, flush=True)
        sys.exit(2)
