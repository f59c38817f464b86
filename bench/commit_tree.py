"""
Run benchmark code against another commit of this repository (shared by the benches).

``worktree(commit, folder)`` checks the commit out in a temporary git worktree, removed
afterwards; ``run_with(source, code, args, cwd)`` runs Python ``code`` in a fresh process
with ``tosm_monitor`` imported from ``source`` (this checkout or a worktree) and returns its
printed words, the last of which must be ``tosm_monitor.__file__``: checked, so a result
never comes from the wrong package.
"""

from contextlib import contextmanager
import os
from pathlib import Path
import subprocess
import sys
from typing import Iterator, List, Sequence

ROOT = Path(__file__).resolve().parent.parent


@contextmanager
def worktree(commit: str, folder: Path) -> Iterator[Path]:
    """Yield ``folder``, a detached git worktree of ``commit``; remove it afterwards."""
    subprocess.run(['git', '-C', str(ROOT), 'worktree', 'add', '--detach', str(folder),
                    commit], check=True, capture_output=True)
    try:
        yield folder
    finally:
        subprocess.run(['git', '-C', str(ROOT), 'worktree', 'remove', '--force',
                        str(folder)], check=False, capture_output=True)


def run_with(source: Path, code: str, args: Sequence[str], cwd: Path) -> List[str]:
    """
    Return the words ``code`` prints, run with ``tosm_monitor`` from ``source``.

    ``cwd`` must not be a checkout (its package would come first); the last word printed,
    ``tosm_monitor.__file__``, is checked to lie under ``source``.
    """
    out = subprocess.run([sys.executable, '-c', code, *map(str, args)],
                         env={**os.environ, 'PYTHONPATH': str(source)}, check=True,
                         capture_output=True, text=True, cwd=str(cwd)).stdout.split()
    if not out or not out[-1].startswith(str(source)):
        raise RuntimeError(f"tosm_monitor came from {out[-1] if out else 'nowhere'}, "
                           f'not {source}')
    return out
