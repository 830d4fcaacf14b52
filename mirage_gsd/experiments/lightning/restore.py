"""Lightning's own ``--ckpt_path`` restore under the project's rules: the file read through the one
checked reader (:class:`CheckedCheckpointIO`, which also holds Ctrl-C while a checkpoint is written),
and whatever the restore meets in a malformed file said in one line naming it
(:func:`restore_errors_in_one_line`)."""

from __future__ import annotations

from pathlib import Path

from lightning.pytorch.plugins.io import TorchCheckpointIO

from mirage_gsd import interrupts
from mirage_gsd.gsd.checkpoint_format import read_task_hparams

#: the file Lightning's fork and spawn launchers (``ddp_fork``, ``ddp_spawn``, ``ddp_notebook``) write
#: rank 0's final weights to, a bare state dict, for the launching process to load after the fit
LAUNCHER_WEIGHTS = ".temp.ckpt"


class CheckedCheckpointIO(TorchCheckpointIO):
    """Lightning's own ``--ckpt_path`` restore reads the file as every other reader does: through
    :func:`mirage_gsd.io.read_checkpoint` (``weights_only`` unless trusted, the structure budget, one
    line for a bad file) and :func:`~mirage_gsd.gsd.checkpoint_format.read_hparams`. The weights a
    fork or spawn launcher hands back (:data:`LAUNCHER_WEIGHTS`) are a bare state dict, read as data
    through :func:`mirage_gsd.io.read_state_dict`."""

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict:
        from mirage_gsd import io

        if Path(path).name == LAUNCHER_WEIGHTS:  # tensors only, written by this run's rank 0 a moment ago
            return io.read_state_dict(path, option="the fork/spawn launcher's weights")
        checkpoint = io.read_checkpoint(path, option="ckpt_path", trust=None if weights_only is None else not weights_only)
        read_task_hparams(checkpoint, f"ckpt_path: {path}")
        return checkpoint

    def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
        with interrupts.held():  # Ctrl-C waits for the file to be whole: half a checkpoint would pass for one
            super().save_checkpoint(checkpoint, path, storage_options)


def restore_errors_in_one_line(trainer) -> None:
    """Whatever Lightning's restore meets in a malformed checkpoint (loop or optimizer state of the
    wrong shape, a missing version key) becomes one line naming the file: the connector's two
    restore steps are wrapped on this trainer; errors of the run after the restore are untouched."""
    import functools

    connector = getattr(trainer, "_checkpoint_connector", None)
    for name in ("_restore_modules_and_callbacks", "restore_training_state"):
        step = getattr(connector, name, None)
        if step is None:
            continue

        @functools.wraps(step)
        def checked(*args, _step=step, **kwargs):
            try:
                return _step(*args, **kwargs)
            except Exception as error:  # noqa: BLE001 - any failure here is the file's
                path = connector._ckpt_path
                text = " ".join(str(error.args[0] if isinstance(error, KeyError) and error.args else error).split())
                if path is None or (isinstance(error, (ValueError, KeyError)) and text.startswith("ckpt_path:")):
                    raise  # not a checkpoint restore, or already the project's one line naming the file
                raise ValueError(f"ckpt_path: {path}: cannot be restored ({type(error).__name__}: {text[:160]})") from None

        setattr(connector, name, checked)


