"""A model folder is checked as data before a model library opens it (``mirage_gsd.io.folders``):
JSON configs within their budget, safetensors headers that tell the truth about the file, tensor
pickles that open weights-only, no adapter config at a model folder's top. Each refusal is one
``ValueError`` naming the file."""

from __future__ import annotations

import json
import os
import struct

import pytest
import torch
from safetensors.torch import save_file

from backbones.budget import MAX_CONFIG_FILE_BYTES, MAX_SAFETENSORS_HEADER_BYTES, read_config_file
from mirage_gsd.io import check_pretrained_folder, check_safetensors_file, check_tensor_pickle


def _safetensors(path, header: dict, data: bytes) -> None:
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + data)


def test_a_true_safetensors_header_reads_back_its_tensors(tmp_path):
    path = tmp_path / "model.safetensors"
    save_file({"a": torch.zeros(2, 3), "b": torch.ones(4, dtype=torch.float16)}, str(path))
    assert check_safetensors_file(path) == {"a": ("F32", (2, 3)), "b": ("F16", (4,))}


@pytest.mark.parametrize(("header", "data", "expected"), [
    ({"a": {"dtype": "F32", "shape": [1000, 1000], "data_offsets": [0, 4_000_000]}}, b"\0" * 16, "do not hold"),
    ({"a": {"dtype": "F32", "shape": [2, 2], "data_offsets": [0, 8]}}, b"\0" * 8, "claims F32 \\[2, 2\\] \\(16 bytes\\)"),
    ({"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
      "b": {"dtype": "F32", "shape": [2], "data_offsets": [4, 12]}}, b"\0" * 12, "overlap or leave a gap"),
    ({"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}}, b"\0" * 12, "describes 8 data bytes, the file holds 12"),
    ({"a": {"dtype": "X99", "shape": [2], "data_offsets": [0, 8]}}, b"\0" * 8, "unknown dtype 'X99'"),
    ({"a": {"dtype": "F32", "shape": [-2], "data_offsets": [0, 8]}}, b"\0" * 8, "no shape"),
    (["not", "a", "mapping"], b"", "not a mapping"),
])
def test_a_lying_safetensors_header_is_refused_naming_the_file(tmp_path, header, data, expected):
    path = tmp_path / "model.safetensors"
    _safetensors(path, header, data)
    with pytest.raises(ValueError, match=expected) as refused:
        check_safetensors_file(path)
    assert str(refused.value).startswith(f"{path}: ")
    assert "\n" not in str(refused.value)


def test_a_header_length_past_the_file_or_the_budget_is_refused_before_it_is_read(tmp_path):
    path = tmp_path / "model.safetensors"
    path.write_bytes(struct.pack("<Q", 10_000) + b"{}")
    with pytest.raises(ValueError, match="claims 10,000 bytes, more than the file's 10"):
        check_safetensors_file(path)
    path.write_bytes(struct.pack("<Q", MAX_SAFETENSORS_HEADER_BYTES + 1) + b"{}")
    with pytest.raises(ValueError, match="over the budget"):
        check_safetensors_file(path)
    path.write_bytes(b"\1\2")
    with pytest.raises(ValueError, match="not a safetensors file"):
        check_safetensors_file(path)


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def test_a_tensor_pickle_opens_weights_only_and_a_code_pickle_is_refused(tmp_path):
    tensors = tmp_path / "pytorch_model.bin"
    torch.save({"w": torch.zeros(3)}, tensors)
    check_tensor_pickle(tensors)
    marker = tmp_path / "RAN"
    hostile = tmp_path / "diffusion_pytorch_model.bin"
    torch.save({"w": _Payload(marker)}, hostile)
    with pytest.raises(ValueError, match="refused: it needs unpickling of posix.system, which could run code"):
        check_tensor_pickle(hostile)
    garbage = tmp_path / "empty_text_embedding.pt"
    garbage.write_bytes(b"not a pickle at all")
    with pytest.raises(ValueError, match="refused: it is not a tensor file"):
        check_tensor_pickle(garbage)
    assert not marker.exists()


def test_a_config_file_is_read_within_its_budget(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"hidden_size": 32}))
    assert read_config_file(path) == {"hidden_size": 32}
    cases = [
        (" " * MAX_CONFIG_FILE_BYTES + "{}", "over the 1,048,576 bytes a config file may hold"),
        ('{"max_depth": NaN}', "NaN is not a JSON number"),
        ("[" * 100_000 + "]" * 100_000, "RecursionError"),
        ('{"a": ', "JSONDecodeError"),
        ("[1, 2]", "holds a JSON list, not a mapping"),
    ]
    for text, expected in cases:
        path.write_text(text)
        with pytest.raises(ValueError, match=expected) as refused:
            read_config_file(path)
        assert str(refused.value).startswith(f"{path}: ")
        assert "\n" not in str(refused.value)


def test_a_model_folder_is_checked_file_by_file_one_level_down(tmp_path):
    (tmp_path / "unet").mkdir()
    (tmp_path / "model_index.json").write_text("{}")
    save_file({"w": torch.zeros(2)}, str(tmp_path / "unet" / "diffusion_pytorch_model.safetensors"))
    (tmp_path / "unet" / "config.json").write_text("{}")
    check_pretrained_folder(tmp_path)
    (tmp_path / "unet" / "config.json").write_text("{broken")
    with pytest.raises(ValueError, match="unet/config.json: not a readable JSON config"):
        check_pretrained_folder(tmp_path)
    (tmp_path / "unet" / "config.json").write_text("{}")
    torch.save({"w": _Payload(tmp_path / "RAN")}, tmp_path / "unet" / "diffusion_pytorch_model.bin")
    with pytest.raises(ValueError, match="unet/diffusion_pytorch_model.bin: refused: it needs unpickling"):
        check_pretrained_folder(tmp_path)
    (tmp_path / "unet" / "diffusion_pytorch_model.bin").unlink()
    (tmp_path / "adapter_config.json").write_text(json.dumps({"base_model_name_or_path": "someone/else"}))
    with pytest.raises(ValueError, match="adapter_config.json: a model folder holds no adapter config at its top"):
        check_pretrained_folder(tmp_path)
    check_pretrained_folder(tmp_path, adapter=True)  # an adapter's own folder holds one
    assert not (tmp_path / "RAN").exists()


def test_a_fifo_or_a_device_in_a_model_folder_is_refused_without_waiting(tmp_path):
    """A FIFO named config.json or model.safetensors hung the check (open waits for a writer), and a
    link to /dev/zero never ends; each is refused unread, naming the file."""
    from _costs import finishes

    for index, name in enumerate(("config.json", "unet/diffusion_pytorch_model.safetensors", "pytorch_model.bin")):
        folder = tmp_path / f"model_{index}"
        (folder / name).parent.mkdir(parents=True)
        (folder / "model_index.json").write_text("{}")
        check_pretrained_folder(folder)
        os.mkfifo(folder / name)
        refused = finishes(lambda folder=folder: check_pretrained_folder(folder), 10)
        assert isinstance(refused, ValueError), refused
        assert str(refused).startswith(f"{folder / name}: not a regular file"), refused
    (tmp_path / "zero").mkdir()
    (tmp_path / "zero" / "model.safetensors").symlink_to("/dev/zero")
    refused = finishes(lambda: check_pretrained_folder(tmp_path / "zero"), 10)
    assert isinstance(refused, ValueError), refused
    assert "model.safetensors: not a regular file" in str(refused), refused
    # the reader of a loader's config refuses a FIFO on its own too (an export's mirage_export.json, a
    # preprocessor_config.json an adapter reads)
    refused = finishes(lambda: read_config_file(tmp_path / "model_0" / "config.json"), 10)
    assert isinstance(refused, ValueError), refused
    assert (str(refused).startswith(f"{tmp_path / 'model_0' / 'config.json'}: not a "
                                                                       "regular file")), refused


def test_a_library_refusal_of_a_hub_folder_is_one_line(tmp_path, monkeypatch):
    """What the folder check cannot see before the library opens a file (a hub download) ends as a
    ValueError naming the base model, not the library's traceback."""
    from backbones.dpt_dinov2 import DPTDinoV2
    from mirage_gsd import registry

    DPTDinoV2().save_pretrained(str(tmp_path))
    (tmp_path / "model.safetensors").unlink()
    torch.save({"w": _Payload(tmp_path / "RAN")}, tmp_path / "pytorch_model.bin")
    monkeypatch.setattr("mirage_gsd.io.check_pretrained_folder", lambda folder: None)
    with pytest.raises(ValueError, match="a weights file needs unpickling.*only safetensors and weights-only") as refused:
        registry.create_backbone("dpt_dinov2", pretrained=str(tmp_path))
    assert str(refused.value).startswith(f"{tmp_path}: ")
    assert "\n" not in str(refused.value)
    assert not (tmp_path / "RAN").exists()


def test_a_hub_style_adapter_config_beside_a_model_is_refused_by_the_adapter_too(tmp_path):
    """transformers would follow it (and peft import its ``megatron_core``): the adapter refuses it
    whichever way the folder came, before any config is read."""
    from backbones.dpt_dinov2 import DPTDinoV2

    DPTDinoV2().save_pretrained(str(tmp_path))
    (tmp_path / "adapter_config.json").write_text(json.dumps({"base_model_name_or_path": "someone/else",
                                                              "megatron_core": "planted", "peft_type": "LORA"}))
    with pytest.raises(ValueError, match="holds an adapter_config.json, which transformers would follow"):
        DPTDinoV2(pretrained=str(tmp_path))
