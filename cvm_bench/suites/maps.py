"""Coverage maps of evaluation episodes: a run's ``eval/episode_XXX.json`` -> PNG / GIF.

The records are the room-coverage env's episode records (plan, trajectory, start, goal,
coverage, ...). The PNG (``cvm-bench coverage-map`` and the report's maps alike) is
``cvm_bench.coverage.pictures.episode_picture``: the reveal replayed along the trajectory,
every floor side by side, titled with the task, method, episode and coverage, with a legend
and a metre scale bar, about 800 px wide. The GIF is ``episode_gif``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

RECORD_KEYS = ("plan", "trajectory", "start", "goal", "coverage")


def episode_files(run_dir: str | Path) -> list[Path]:
    """The run's evaluation episode records, sorted by episode number."""
    d = Path(run_dir) / "eval"
    files = [p for p in d.glob("episode_*.json") if re.fullmatch(r"episode_\d+\.json", p.name)] if d.is_dir() else []
    return sorted(files, key=lambda p: int(p.stem.split("_")[1]))


def load_episode(run_dir: str | Path, episode: int | None = None) -> tuple[Path, dict[str, Any]]:
    """(path, record) of evaluation episode ``episode`` (default: the first one) of a run.

    Raises ValueError naming the run, the valid episode numbers, or the bad file.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"{run_dir} is not a run directory")
    files = episode_files(run_dir)
    if not files:
        raise ValueError(f"{run_dir} has no evaluation episode records (eval/episode_XXX.json); coverage maps "
                         f"exist only for room-coverage runs that finished their final evaluation")
    numbers = [int(p.stem.split("_")[1]) for p in files]
    if episode is None:
        path = files[0]
    elif episode in numbers:
        path = files[numbers.index(episode)]
    else:
        raise ValueError(f"episode {episode} not found in {run_dir / 'eval'}; valid: {numbers}")
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read the episode record ({e})") from None
    missing = [k for k in RECORD_KEYS if not isinstance(record, dict) or k not in record]
    if missing:
        raise ValueError(f"{path}: not an episode record (missing {', '.join(missing)})")
    # what the picture's title names, when the record itself does not say
    record.setdefault("episode", int(path.stem.split("_")[1]))
    if "method" not in record:
        method = _run_method(run_dir)
        if method is not None:
            record["method"] = method
    return path, record


def _run_method(run_dir: Path) -> str | None:
    """The run's method from its config.json (None if unreadable)."""
    try:
        method = json.loads((run_dir / "config.json").read_text()).get("method")
    except (OSError, ValueError, AttributeError):
        return None
    return method if isinstance(method, str) else None


def write_map(record: dict[str, Any], out: str | Path) -> Path:
    """Draw ``record``'s coverage map (``episode_picture``: title, legend, scale bar) to the PNG ``out``."""
    from cvm_bench.coverage.pictures import episode_picture
    from cvm_bench.coverage.render import save_png

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return save_png(episode_picture(record), out)


def write_gif(record: dict[str, Any], out: str | Path) -> Path:
    """The reveal along the trajectory as an animated GIF at ``out`` (``episode_gif``)."""
    from cvm_bench.coverage.pictures import episode_gif

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    episode_gif(record, out)
    return out
