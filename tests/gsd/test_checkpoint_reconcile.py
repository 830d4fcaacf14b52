"""A checkpoint's hyper-parameters against a config (mirage_gsd/gsd/checkpoint_reconcile.py): what
the tensors depend on comes from the checkpoint, a conflict is one ValueError naming the option and
both values, and what may change stays the config's. The command-line side is tests/cli/test_config_precedence.py."""

from __future__ import annotations

import pytest

from mirage_gsd.gsd.checkpoint_reconcile import reconcile_checkpoint

GSD_LOSS = "mirage_gsd.gsd.losses.GSDLoss"
#: GSDModule's defaults for the options the rule reads, as its signature gives them
DEFAULTS = {"backbone": "dpt_dinov2", "backbone_args": None, "finetune": "lora", "lora": None,
            "separate_teacher": False, "loss": None}


def _args(pretrained=None, **other):
    args = dict(other)
    if pretrained is not None:
        args["pretrained"] = pretrained
    return args


def test_a_moved_base_model_may_be_given_but_its_architecture_may_not_change(tmp_path):
    saved = {"backbone_args": _args(str(tmp_path / "old_base"), size="tiny")}
    moved = str(tmp_path / "new_base")
    updates = reconcile_checkpoint("K.ckpt", saved, {"backbone_args": _args(moved)}, DEFAULTS)
    assert updates["backbone_args"] == {"pretrained": moved, "size": "tiny"}
    # nothing given: the checkpoint's base, as recorded
    updates = reconcile_checkpoint("K.ckpt", saved, {"backbone_args": None}, DEFAULTS)
    assert updates["backbone_args"] == saved["backbone_args"]
    with pytest.raises(ValueError, match=r"model\.backbone_args\.size.*'tiny'.*'large'"):
        reconcile_checkpoint("K.ckpt", saved, {"backbone_args": _args(moved, size="large")}, DEFAULTS)


def test_a_fixed_option_left_at_its_default_takes_the_checkpoints_and_a_set_one_must_agree():
    saved = {"backbone": "zoedepth", "finetune": "full", "lora": {"r": 4, "alpha": 8}}
    given = dict(DEFAULTS)
    updates = reconcile_checkpoint("K.ckpt", saved, given, DEFAULTS)
    assert updates == {"backbone": "zoedepth", "finetune": "full", "lora": {"r": 4, "alpha": 8}}
    # the same LoRA settings spelt with their defaults filled in are no conflict, and set nothing
    same = {**given, "backbone": "zoedepth", "finetune": "full",
            "lora": {"r": 4, "alpha": 8, "dropout": 0.05, "bias": "none"}}
    assert reconcile_checkpoint("K.ckpt", saved, same, DEFAULTS) == {}
    with pytest.raises(ValueError) as refused:
        reconcile_checkpoint("K.ckpt", saved, {**same, "lora": {"r": 8, "alpha": 8}}, DEFAULTS)
    line = str(refused.value)
    assert line.startswith("model.lora.r: K.ckpt was trained with 4 but the config asks for 8")
    assert "\n" not in line


def test_the_loss_comes_whole_from_the_checkpoint_unless_given_and_its_gate_shape_must_agree():
    saved = {"loss": {"class_path": GSD_LOSS, "init_args": {"gate_hidden": 16, "planes": 3}}}
    assert reconcile_checkpoint("K.ckpt", saved, dict(DEFAULTS), DEFAULTS) == {"loss": saved["loss"]}
    # other weights are the config's own: nothing taken from the checkpoint
    weighted = {"class_path": GSD_LOSS, "init_args": {"gate_hidden": 16, "weights": {"nkp": 2.0}}}
    assert reconcile_checkpoint("K.ckpt", saved, {**DEFAULTS, "loss": weighted}, DEFAULTS) == {}
    with pytest.raises(ValueError, match=r"^model\.loss\.gate_hidden: K\.ckpt was trained with 16 but the config "
                                         r"asks for 32"):
        reconcile_checkpoint("K.ckpt", saved, {**DEFAULTS, "loss": {"class_path": GSD_LOSS}}, DEFAULTS)


def test_options_that_may_change_are_never_taken_from_the_checkpoint():
    saved = {"results_dir": "/old/results", "view_backward": "sequential", "backbone": "dpt_dinov2"}
    assert reconcile_checkpoint("K.ckpt", saved, {**DEFAULTS, "results_dir": "/new"}, DEFAULTS) == {}
