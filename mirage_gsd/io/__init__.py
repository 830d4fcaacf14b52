"""File readers shared by the data sets and benchmarks, one module per kind of file:

- :mod:`~mirage_gsd.io.images`: the one guarded image decoder (:func:`decode_image`, the pixel
  budget), :func:`load_image` (float32 RGB in [0, 1], converted by :func:`rgb_float`) and the one
  image-to-tensor conversion;
- :mod:`~mirage_gsd.io.maps`: scalar maps (depth, disparity) and binary masks;
- :mod:`~mirage_gsd.io.photos`: finding photos and reading them upright (EXIF orientation);
- :mod:`~mirage_gsd.io.checkpoints`: reading a checkpoint without running its code;
- :mod:`~mirage_gsd.io.files`: the guarded reader of JSON, JSON Lines, LabelMe and ``.npy`` files
  (regular files only, byte, depth, point and element caps: :func:`read_json`, :func:`read_npy`),
  the data-root rule for paths a manifest names, a file's digest, a writable output folder.
- :mod:`~mirage_gsd.io.folders`: a model folder (export, base model, adapter, mask) checked as data
  before a model library opens it.

Every public name is re-exported here, so ``from mirage_gsd.io import load_image`` reads as it
always did. Every failure is a ``ValueError`` whose message starts with the offending path.
"""

from mirage_gsd.io.checkpoints import (
    CHECKPOINT_MAX_DEPTH,
    CHECKPOINT_MAX_ELEMENTS,
    TRUST_ENV,
    TRUST_FLAG,
    TRUST_NO,
    TRUST_YES,
    UnsafeCheckpoint,
    check_structure,
    plain_values,
    read_checkpoint,
    read_state_dict,
    refused_type,
    trust_checkpoints,
    unsafe_checkpoint,
)
from mirage_gsd.io.files import (
    ANNOTATION_MAX_POINTS,
    JSON_MAX_DEPTH,
    NPY_KINDS,
    NPY_MAX_BYTES,
    NPY_MAX_ELEMENTS,
    POLYGON_MAX_POINTS,
    TEXT_MAX_BYTES,
    FileRefused,
    check_writable_folder,
    confined_path,
    file_digest,
    json_depth,
    parse_json,
    read_bytes,
    read_json,
    read_labelme,
    read_npy,
    read_text,
)
from mirage_gsd.io.folders import (
    check_pretrained_folder,
    check_safetensors_file,
    check_tensor_pickle,
)
from mirage_gsd.io.images import (
    DEFAULT_PIXEL_BUDGET,
    EXIF_ORIENTATION,
    FILE_SLACK_BYTES,
    MAX_BYTES_PER_PIXEL,
    PIXEL_BUDGET_ENV,
    PIXEL_BUDGET_FLAG,
    ImageDecodeError,
    ImageHeader,
    PathLike,
    check_complete,
    decode_image,
    image_header,
    image_tensor,
    load_image,
    pixel_budget,
    rgb_float,
)
from mirage_gsd.io.maps import (
    load_binary_mask,
    load_map,
)
from mirage_gsd.io.photos import (
    ANNOTATION_FOLDER_WORDS,
    ANNOTATION_FOLDERS,
    ANNOTATION_STEM_SUFFIXES,
    IMAGE_SUFFIXES,
    exif_orientation,
    find_images,
    load_photo,
    orient,
    photo_size,
    resolve_images,
)

__all__ = [
    "ANNOTATION_FOLDERS",
    "ANNOTATION_FOLDER_WORDS",
    "ANNOTATION_MAX_POINTS",
    "ANNOTATION_STEM_SUFFIXES",
    "CHECKPOINT_MAX_DEPTH",
    "CHECKPOINT_MAX_ELEMENTS",
    "DEFAULT_PIXEL_BUDGET",
    "EXIF_ORIENTATION",
    "FILE_SLACK_BYTES",
    "FileRefused",
    "IMAGE_SUFFIXES",
    "ImageDecodeError",
    "ImageHeader",
    "JSON_MAX_DEPTH",
    "MAX_BYTES_PER_PIXEL",
    "NPY_KINDS",
    "NPY_MAX_BYTES",
    "NPY_MAX_ELEMENTS",
    "PIXEL_BUDGET_ENV",
    "PIXEL_BUDGET_FLAG",
    "POLYGON_MAX_POINTS",
    "PathLike",
    "TEXT_MAX_BYTES",
    "TRUST_ENV",
    "TRUST_FLAG",
    "TRUST_NO",
    "TRUST_YES",
    "UnsafeCheckpoint",
    "check_complete",
    "check_pretrained_folder",
    "check_safetensors_file",
    "check_structure",
    "check_tensor_pickle",
    "check_writable_folder",
    "confined_path",
    "decode_image",
    "exif_orientation",
    "file_digest",
    "find_images",
    "image_header",
    "image_tensor",
    "json_depth",
    "load_binary_mask",
    "load_image",
    "load_map",
    "load_photo",
    "orient",
    "parse_json",
    "photo_size",
    "pixel_budget",
    "plain_values",
    "read_bytes",
    "read_checkpoint",
    "read_state_dict",
    "read_json",
    "read_labelme",
    "read_npy",
    "read_text",
    "refused_type",
    "resolve_images",
    "rgb_float",
    "trust_checkpoints",
    "unsafe_checkpoint",
]
