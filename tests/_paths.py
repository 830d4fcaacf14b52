"""Where the shared fixture lies: ``shared/`` beside the checkout (CI and sessions), or
``$MIRAGE_FIXTURES`` when set."""

import os
from pathlib import Path

FIXTURE_ROOT = Path(
    os.environ.get("MIRAGE_FIXTURES", Path(__file__).resolve().parents[2] / "shared" / "fixtures")
) / "mirage_small"

if not FIXTURE_ROOT.is_dir():  # fail loudly: a missing fixture must not turn into skipped tests
    raise FileNotFoundError(f"{FIXTURE_ROOT}: shared benchmark fixture not found (set MIRAGE_FIXTURES)")


def split_benchmark(root: Path) -> tuple[Path, Path]:
    """A writable copy of the fixture's scenes under ``root`` with a train/val/test manifest."""
    import shutil

    from mirage_gsd.scenes.instances import make_instances, write_manifest

    images = root / "images"
    shutil.copytree(FIXTURE_ROOT / "images", images)
    manifest = root / "instances.jsonl"
    write_manifest(make_instances(images, val_share=0.2, manifest_dir=root), manifest)
    return images, manifest


def run_cli(args: list[str]) -> None:
    """``python -m mirage_gsd ARGS`` in-process; LightningCLI and the tools exit after running."""
    from mirage_gsd.cli import main

    code = None
    try:
        main(args)
    except SystemExit as exit_:
        code = exit_.code
    assert code in (0, None), f"{args[0]} exited with {code}"


def save_trained_checkpoint(module, ckpt: Path, seed: int = 1) -> Path:
    """``module`` with random non-zero LoRA B matrices (zero at init: the student would equal the
    teacher), saved as ``fit`` saves it (GSDModule stores its hyper-parameters as plain values:
    the LoRASettings given here come back as a dict under ``weights_only=True``)."""
    import torch
    from lightning.pytorch import Trainer

    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, parameter in module.named_parameters():
            if ".lora_B." in name:
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.2)
    trainer = Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(ckpt)
    return ckpt


def world_with_validation(root: Path, scenes: int = 16) -> Path:
    """A small Mirage World under ``root/world`` (96x128 renders) whose manifest keeps 30% of the train
    scenes for validation: what a gate chosen on validation scenes needs."""
    from mirage_gsd.scenes.instances import make_instances, write_manifest
    from mirage_gsd.world import generate_world

    world = root / "world"
    generate_world(world, scenes=scenes, seed=3, size=(96, 128), progress=False)
    write_manifest(make_instances(world / "scenes", val_share=0.3, manifest_dir=world, on_error=lambda _: None),
                   world / "instances.jsonl")
    return world
