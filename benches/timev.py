"""Run a command under GNU time (`/usr/bin/time -v`) and read back its wall time and peak RSS.

Shared by the whole-command benches (`pipeline.py`, `large_sets.py`): GNU time reports the
peak of the whole process tree's resident memory, which is what a user's machine must hold.
"""

import re
import subprocess

_WALL = re.compile(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)")
_RSS = re.compile(r"Maximum resident set size \(kbytes\): (\d+)")


def parse(stderr):
    """(wall seconds, peak RSS in MiB) from the report GNU time appends to stderr."""
    m = _WALL.search(stderr)
    r = _RSS.search(stderr)
    if m is None or r is None:
        raise ValueError("no GNU time report in the command's stderr")
    wall = int(m.group(1) or 0) * 3600 + int(m.group(2)) * 60 + float(m.group(3))
    return wall, int(r.group(1)) / 1024


def run(cmd):
    """Run `cmd` under `/usr/bin/time -v`: (completed process, wall s, peak RSS MiB).

    The wall time and RSS are None when the command failed before GNU time could report.
    """
    p = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True)
    try:
        wall, rss = parse(p.stderr)
    except ValueError:
        wall, rss = None, None
    return p, wall, rss
