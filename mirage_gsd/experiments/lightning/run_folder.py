"""A run's folder (``trainer.default_root_dir``): what its ``checkpoints/final.ckpt`` says of the fit
(:func:`final_state`), the refusal of a fit into a folder that holds a run it does not resume
(:func:`keep_finished_run`), and the checkpoint a test takes (:func:`best_checkpoint`)."""

from __future__ import annotations

from pathlib import Path

from mirage_gsd.callbacks.run import FINISHED, fit_ended
from mirage_gsd.experiments.lightning.tasks import TASK_DEFAULTS
from mirage_gsd.io import read_checkpoint

#: ``--ckpt_path`` values Lightning resolves inside the run's own folder
LIGHTNING_CKPT_NAMES = ("last", "best", "hpc", "registry")


def resumes_own_run(root: Path, ckpt_path: str | None) -> bool:
    """Whether ``--ckpt_path`` continues the run of the folder ``root`` (a file inside it, or a name
    Lightning looks up there), not another run's checkpoint."""
    if not ckpt_path:
        return False
    if str(ckpt_path) in LIGHTNING_CKPT_NAMES:
        return True
    return Path(root).resolve() in Path(ckpt_path).resolve().parents


def final_state(final: Path) -> dict:
    """What a run's ``final.ckpt`` says of its fit: ``ended`` (:func:`~mirage_gsd.callbacks.run.fit_ended`:
    ``"finished"``, the signal or error that stopped it, ``None`` when not recorded), ``step`` and
    ``try_out`` (written by a ``fast_dev_run``: a smoke test of the set-up, not a run worth keeping);
    ``{}`` when it cannot be read."""
    try:
        checkpoint = read_checkpoint(final)
    except (OSError, ValueError):
        return {}  # unreadable: kept, the user decides
    return {"ended": fit_ended(checkpoint), "step": checkpoint.get("global_step"),
            "try_out": bool(checkpoint.get("mirage_gsd", {}).get("fast_dev_run"))}


def keep_finished_run(root: Path, ckpt_path: str | None, overwrite: bool) -> None:
    """A fit into a folder that holds a run (``checkpoints/final.ckpt``) is refused in one line
    unless it resumes that run (``--ckpt_path`` to a checkpoint of that folder: another run's
    checkpoint would replace this one's ``final.ckpt``) or ``--overwrite_run=true`` replaces it.
    The line says whether the run finished or was stopped (Ctrl-C, SIGTERM, an error) and how to
    resume the latter.

    A ``fast_dev_run`` try-out (one batch, docs/plugins.md's plugin check) leaves a ``final.ckpt`` marked
    as such: the next fit replaces it without a flag, so a try-out can be repeated, while a trained
    run stays protected from a try-out too. When a run is replaced, its checkpoints go first
    (Lightning would write ``last-v1.ckpt`` beside them)."""
    checkpoints = root / "checkpoints"
    final = checkpoints / "final.ckpt"
    if not final.is_file() or resumes_own_run(root, ckpt_path):
        return
    state = final_state(final)
    if not overwrite and not state.get("try_out"):
        other = f" (--ckpt_path {ckpt_path} is another run's checkpoint)" if ckpt_path else ""
        ended = state.get("ended")
        if ended not in (None, FINISHED):
            raise ValueError(f"trainer.default_root_dir: {root} holds a run stopped by {ended} after step "
                             f"{state.get('step')} ({final}){other}; resume it with --ckpt_path {final}, pick another "
                             "--trainer.default_root_dir, or replace it with --overwrite_run=true")
        raise ValueError(f"trainer.default_root_dir: {root} holds a finished run ({final}){other}; "
                         "pick another --trainer.default_root_dir, resume it with --ckpt_path to its own "
                         "checkpoints, or replace it with --overwrite_run=true")
    for old in checkpoints.glob("*.ckpt"):
        old.unlink()


def best_checkpoint(runs: Path) -> Path:
    """The checkpoint a test of the GSD run in ``runs`` takes: the newest best-on-validation one
    (GSD's checkpoint filename, :data:`~mirage_gsd.experiments.lightning.tasks.TASK_DEFAULTS`), else ``final.ckpt``."""
    prefix = TASK_DEFAULTS["gsd"]["checkpoint.filename"].split("{", 1)[0]
    candidates = sorted(runs.rglob(f"{prefix}*.ckpt"), key=lambda p: p.stat().st_mtime)
    if candidates:
        return candidates[-1]
    final = runs / "checkpoints" / "final.ckpt"
    if final.exists():
        return final
    raise FileNotFoundError(f"{runs}: no checkpoint written by fit")
