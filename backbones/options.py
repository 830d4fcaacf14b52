"""What a file may set for an adapter, in plain data: the :class:`Option` vocabulary an adapter's
``file_options`` is written in, and the loader arguments no file or config sets (:data:`LOADER_KEYS`).

No torch here: the framework reads these declarations (``mirage_gsd.registry.check_file_options``)
before anything heavy is imported or built.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

#: keyword arguments of the model libraries' loaders (``from_pretrained``) that only the adapter sets, never a
#: config: they choose what is unpickled, which code runs, which files and which weights load
LOADER_KEYS = (
    "weights_only", "trust_remote_code", "dtype", "torch_dtype", "device_map", "local_files_only", "revision",
    "use_safetensors", "cache_dir", "token", "subfolder", "variant", "force_download", "proxies", "state_dict",
    "quantization_config", "attn_implementation", "key_mapping", "gguf_file", "low_cpu_mem_usage",
    "offload_folder", "max_memory", "adapter_kwargs", "_adapter_model_path", "custom_pipeline", "use_kernels",
    "kernel_config", "ignore_mismatched_sizes", "output_loading_info", "from_flax", "from_tf", "disable_mmap",
)

OptionKind = Literal["int", "float", "bool", "str", "choice", "list", "mapping", "any_of", "config"]


@dataclass(frozen=True)
class Option:
    """What a file may give one adapter argument (or one key of its ``config``): a kind and its bounds.

    Plain data, read by the framework's one checker (:func:`mirage_gsd.registry.check_file_options`).
    Build one with the constructors: ``Option.integer(1, 4096)``, ``Option.number(0, 10)``,
    ``Option.flag()``, ``Option.text()``, ``Option.choice("a", "b")``, ``Option.sequence(item, most=8)``,
    ``Option.mapping({...})``, ``Option.any_of(a, b)`` and, for the ``config`` argument,
    ``Option.config(tiny={...}, pretrained={...})``: the keys a file may set for a tiny random build
    (``pretrained`` null) and over a pretrained model's config, each a mapping of key to ``Option``.
    ``nullable`` lets ``null`` through.
    """

    kind: OptionKind
    low: float | None = None
    high: float | None = None
    choices: tuple[Any, ...] = ()
    #: ``list``: the items' option; ``any_of``: the alternatives
    items: tuple[Option, ...] = ()
    #: ``mapping``: its keys; ``config``: the keys of a tiny build
    keys: Mapping[str, Option] = field(default_factory=dict)
    #: ``config``: the keys a file may set over a pretrained model's config
    pretrained_keys: Mapping[str, Option] = field(default_factory=dict)
    #: ``list``: the most items; ``str``: the most characters
    most: int = 0
    fewest: int = 0
    nullable: bool = False

    @classmethod
    def integer(cls, low: int, high: int, nullable: bool = False) -> Option:
        return cls("int", low=low, high=high, nullable=nullable)

    @classmethod
    def number(cls, low: float, high: float, nullable: bool = False) -> Option:
        return cls("float", low=low, high=high, nullable=nullable)

    @classmethod
    def flag(cls, nullable: bool = False) -> Option:
        return cls("bool", nullable=nullable)

    @classmethod
    def text(cls, most: int = 4096, nullable: bool = False) -> Option:
        return cls("str", most=most, nullable=nullable)

    @classmethod
    def choice(cls, *choices: Any, nullable: bool = False) -> Option:
        return cls("choice", choices=tuple(choices), nullable=nullable)

    @classmethod
    def sequence(cls, item: Option, most: int, fewest: int = 1, nullable: bool = False) -> Option:
        return cls("list", items=(item,), most=most, fewest=fewest, nullable=nullable)

    @classmethod
    def mapping(cls, keys: Mapping[str, Option], nullable: bool = False) -> Option:
        return cls("mapping", keys=dict(keys), nullable=nullable)

    @classmethod
    def any_of(cls, *options: Option, nullable: bool = False) -> Option:
        return cls("any_of", items=tuple(options), nullable=nullable)

    @classmethod
    def config(cls, tiny: Mapping[str, Option], pretrained: Mapping[str, Option] | None = None) -> Option:
        return cls("config", keys=dict(tiny), pretrained_keys=dict(pretrained or {}), nullable=True)


def apply_config_overrides(config: Any, overrides: Mapping[str, Any] | None, where: str) -> Any:
    """``config`` (a model library's config object) with each of ``overrides`` set as an attribute, the
    way an adapter changes a pretrained model's config without handing a key to ``from_pretrained``
    (where an unknown key would become a loader argument): a key the config does not have, or one of
    :data:`LOADER_KEYS`, is a ``ValueError`` naming ``where``."""
    for key, value in (overrides or {}).items():
        if key in LOADER_KEYS:
            raise ValueError(f"{where}: config.{key} is a loader argument the adapter sets itself, not a config value")
        if not hasattr(config, key):
            raise ValueError(f"{where}: config has no attribute {key!r} to override")
        setattr(config, key, value)
    return config


#: the ``pretrained`` argument as a file may give it: a local folder or a hub id (resolved and, when local,
#: checked as data by the framework before the adapter sees it), or null for a tiny random build
PRETRAINED = Option.text(most=4096, nullable=True)
#: a seed of a random build or a noise field
SEED = Option.integer(0, 2**32 - 1)
