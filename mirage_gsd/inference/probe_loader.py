"""What ``probe`` loads for its ``kind: checkpoint`` and ``kind: export`` entries: the
:data:`~mirage_gsd.benchmark.probe.CheckpointLoader` the command passes in (the benchmark builds no
model from a checkpoint itself: it stands beside ``gsd``, below this package)."""

from __future__ import annotations

from mirage_gsd.inference.checkpoint import load_module


def probe_network(entry, device: str = "cpu"):
    """The network of a probe ``kind: checkpoint`` or ``kind: export`` entry, on ``device`` in eval
    mode: the probe's :data:`~mirage_gsd.benchmark.probe.CheckpointLoader`. A checkpoint's ``args``
    update its recorded backbone arguments; an export is read as
    :func:`~mirage_gsd.inference.api.load_model` reads it. ``who`` picks the student or the teacher,
    ``mask`` tames the student (the gated student, or with ``repair: plane`` detect-and-repair)."""
    from mirage_gsd.benchmark.probe import ProbeError, probe_pretrained_setting
    from mirage_gsd.gsd.mask.gate import GatedStudent
    from mirage_gsd.gsd.mask.network import load_mask_network
    from mirage_gsd.registry import FileOptionError

    try:
        network = None if entry.mask is None else load_mask_network(entry.mask, option="mask").to(device)
    except ValueError as err:
        raise ProbeError(entry.models_file or entry.path, f"model {entry.name!r}: {err}") from None
    if entry.kind == "export":
        from mirage_gsd.inference.api import load_model

        try:
            arguments = {k: v for k, v in (entry.args or {}).items() if k != "pretrained"}
            model = load_model(entry.path, who=entry.who, device=device, mask=entry.mask, repair=entry.repair,
                               **arguments)
        except (KeyError, ValueError, FileNotFoundError) as err:
            text = " ".join(str(err.args[0] if isinstance(err, KeyError) and err.args else err).split())
            raise ProbeError(entry.path, text.removeprefix(f"{entry.path}: ")) from None
        return model.network
    try:
        module = load_module(entry.path, backbone_args=entry.args or None,
                             pretrained_option=probe_pretrained_setting(entry),
                             args_source=f"{entry.models_file}: model {entry.name!r}: args")
    except FileOptionError as err:  # the models file's arguments, not the checkpoint's
        raise ProbeError(entry.models_file, str(err).removeprefix(f"{entry.models_file}: ")) from None
    except (KeyError, ValueError, FileNotFoundError) as err:
        text = " ".join(str(err.args[0] if isinstance(err, KeyError) and err.args else err).split())
        raise ProbeError(entry.path, text.removeprefix(f"{entry.path}: ")) from None
    # move the whole module: a LoRA teacher runs the student's weights without registering them
    module.to(device).eval()
    if network is not None:  # tamed: the teacher outside the mask, the student (or a plane) inside
        return GatedStudent(module.student, module.teacher, network, repair=entry.repair).eval()
    return module.student if entry.who == "student" else module.teacher
