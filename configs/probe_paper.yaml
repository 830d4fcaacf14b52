# The paper's Table 1 probe on 3D-Mirage: every Table 1 model a built-in plugin loads by hub id,
# and saved-prediction rows for the ones no built-in adapter loads.
#   python -m mirage_gsd data 3d-mirage --out /data/3d-mirage
#   python -m mirage_gsd instances --root /data/3d-mirage --val-share 0.05
#   python -m mirage_gsd probe --manifest /data/3d-mirage/instances.jsonl --models configs/probe_paper.yaml \
#       --size 480 640 --device cuda --out probe/paper
# Both views are rendered at 640x480 (--size 480 640, the paper's processing size); each model then
# resizes them as its released processor does, written out below so each row states it:
# Depth-Anything towards 518 keeping the aspect, sides multiples of 14 (480x640 -> 518x686), ZoeDepth
# reflect-padded then towards 384x512, multiples of 32 (-> 384x512), Marigold longer side 768
# (-> 576x768); every prediction comes back at 480x640. Scores depend on the prediction size (t is a sum over pixels), so rows
# from saved predictions must be saved at 480x640 too. Each row is scored on its model's own output:
# disparity (relative Depth-Anything), metres (metric Depth-Anything, ZoeDepth, Depth Pro), affine
# depth in [0, 1] (Marigold).
# Weights come from the hub on first use (or a local folder: replace the hub id by its path); offline,
# from the hub cache (HF_HOME) once `hf download <id>` has fetched each id below.
# The predictions rows need their folders, made as written at the end of this file: until then
# `probe` runs the other models and lists those rows at the end as "not run" with their
# how_to_make line; `--only NAME ...` runs a subset.
# paper_row names the paper's row (mirage_gsd/assets/paper/table1.csv, transcribed from "The 3D
# Mirage: Probing and Taming 3D Hallucinations"); paper_dcs / paper_ccs (CCS x1e-4, as the paper
# prints it) are that row's numbers, checked against it when the list is read. table.md and
# table.csv put them beside the measured ones with measured / paper.
# Every Table 1 row has an entry here but two: "Marigold" (its own inference setting, see
# marigold-lcm below) and "GSD (DAv2-L student)", which needs a trained checkpoint:
#   - {name: gsd-dav2-large, kind: checkpoint, path: ../runs/dav2_large_gsd/checkpoints/final.ckpt,
#      paper_row: "GSD (DAv2-L student)", paper_dcs: 58.64, paper_ccs: 1.907}

# Depth-Anything v1 (relative disparity).
- name: dav1-small
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: LiheYoung/depth-anything-small-hf, input_size: 518}
  paper_row: DA-S
  paper_dcs: 459.8
  paper_ccs: 6.76
- name: dav1-base
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: LiheYoung/depth-anything-base-hf, input_size: 518}
  paper_row: DA-B
  paper_dcs: 482.7
  paper_ccs: 6.23
- name: dav1-large
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: LiheYoung/depth-anything-large-hf, input_size: 518}
  paper_row: DA-L
  paper_dcs: 495.0
  paper_ccs: 6.03

# Depth-Anything v2 (relative disparity).
- name: dav2-small
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Small-hf, input_size: 518}
  paper_row: DAv2-S
  paper_dcs: 1007
  paper_ccs: 15.12
- name: dav2-base
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Base-hf, input_size: 518}
  paper_row: DAv2-B
  paper_dcs: 881.0
  paper_ccs: 13.59
- name: dav2-large
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Large-hf, input_size: 518}
  paper_row: DAv2-L
  paper_dcs: 994.6
  paper_ccs: 14.66

# Depth-Anything v2 metric (metres; the checkpoint's config says so: max_depth 20 indoor, 80 outdoor),
# Table 1's DAv2-IS/IB/IL and DAv2-OS/OB/OL.
- name: dav2-metric-indoor-small
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf, input_size: 518}
  paper_row: DAv2-IS
  paper_dcs: 840.1
  paper_ccs: 29.24
- name: dav2-metric-indoor-base
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Metric-Indoor-Base-hf, input_size: 518}
  paper_row: DAv2-IB
  paper_dcs: 706.9
  paper_ccs: 23.15
- name: dav2-metric-indoor
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf, input_size: 518}
  paper_row: DAv2-IL
  paper_dcs: 824.5
  paper_ccs: 23.48
- name: dav2-metric-outdoor-small
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf, input_size: 518}
  paper_row: DAv2-OS
  paper_dcs: 1384
  paper_ccs: 62.03
- name: dav2-metric-outdoor-base
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Metric-Outdoor-Base-hf, input_size: 518}
  paper_row: DAv2-OB
  paper_dcs: 1439
  paper_ccs: 58.04
- name: dav2-metric-outdoor
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: depth-anything/Depth-Anything-V2-Metric-Outdoor-Large-hf, input_size: 518}
  paper_row: DAv2-OL
  paper_dcs: 1085
  paper_ccs: 39.20

# ZoeDepth (BEiT-L/16 at 384, NYU + KITTI heads, metres). Table 1's 589.3 is also the transfer
# table's teacher (589.27 -> 335.12 with configs/zoedepth_gsd.yaml).
- name: zoedepth
  kind: plugin
  backbone: zoedepth
  args: {pretrained: Intel/zoedepth-nyu-kitti, processing_size: [384, 512], ensure_multiple_of: 32}
  paper_row: ZoeDepth
  paper_dcs: 589.3
  paper_ccs: 15.05

# Marigold: the adapter runs ONE denoising step (backbones/unet_diffusion.py), so it needs a
# one-step checkpoint: the LCM distillation (LCMScheduler, default_denoising_steps 1). Not
# prs-eth/marigold-depth-v1-0: its DDIM scheduler has the default "leading" spacing with
# steps_offset 1, so one step runs the UNet at t = 1 on a t = 999 latent (measured: DDIMScheduler
# with its settings gives timesteps [1]); that model needs 10-50 steps and an ensemble, i.e. the
# diffusers MarigoldDepthPipeline, and then a predictions row like the ones below.
# prs-eth/marigold-depth-v1-1 (DDIM, "trailing" spacing) also runs here in one step.
# The one step starts from a zero depth latent (the pipeline's default is fresh noise).
# Paper numbers: this row reproduces the paper's transfer-table teacher, "Marigold teacher (LCM
# single step)", DCS 2009 / CCS 77.5 (mirage_gsd/assets/paper/taming.csv, id marigold_lcm_teacher):
# the same LCM model in one step, which configs/marigold_gsd.yaml tames. Table 1 lists Marigold at
# DCS 1427 / CCS 46.96 under Marigold's own inference setting, which this one-step adapter does not
# run; to compare against that row, save the diffusers pipeline's predictions in that setting as a
# predictions entry (like the ones below) with paper_row: Marigold.
- name: marigold-lcm
  kind: plugin
  backbone: unet_diffusion
  args: {pretrained: prs-eth/marigold-depth-lcm-v1-0, processing_resolution: 768}
  paper_row: marigold_lcm_teacher
  paper_dcs: 2009
  paper_ccs: 77.5

# Models no built-in adapter loads: their saved predictions, in the score layout
# (<path>/full/<scene>.npy and <path>/crop/<id>.npy, float32 (480, 640)).
# - Depth Pro: transformers has DepthProForDepthEstimation (apple/DepthPro-hf), but no built-in
#   adapter wraps it (dpt_dinov2 builds DepthAnythingForDepthEstimation only; Depth Pro has its own
#   fixed 1536x1536 multi-scale processor and field-of-view head). A plugin would be a new adapter
#   (docs/plugins.md); until then, predictions.
# - MiDaS / DPT: transformers has DPTForDepthEstimation (Intel/dpt-large, Intel/dpt-hybrid-midas,
#   Intel/dpt-beit-large-512: take the variant of the paper's Table 1), but dpt_dinov2 cannot load
#   it: another model class, config and head than Depth-Anything's.
# - DepthFM: neither transformers nor diffusers has it; it needs the depth-fm library (CompVis) and
#   its flow-matching ODE sampler, which unet_diffusion's one diffusion step is not.
# To make a folder, render the views exactly as the plugin rows get them and save the outputs
# (`predict` below is the model's image (3, 480, 640) in [0, 1] -> numpy (480, 640)):
#   import numpy as np; from pathlib import Path
#   from mirage_gsd.scenes.annotations import load_scene
#   from mirage_gsd.gsd.data.datamodule import ViewRenderer
#   from mirage_gsd.scenes.instances import read_manifest
#   from mirage_gsd.io import load_image
#   views, out = ViewRenderer(full_size=(480, 640), crop_size=(480, 640)), Path("predictions/depth-pro")
#   for r in read_manifest("/data/3d-mirage/instances.jsonl"):
#       if r["split"] != "test": continue
#       item = views.render(load_image(r["image_path"]), r["crop_box"], load_scene(r["annotation_path"]),
#                           item_id=r["id"], scene_key=r["scene"])
#       for view, key in (("full", r["scene"]), ("crop", r["id"])):
#           (out / view).mkdir(parents=True, exist_ok=True)
#           np.save(out / view / f"{key}.npy", predict(item[view]).astype(np.float32))
# then check it alone: python -m mirage_gsd score --manifest ... --predictions predictions/depth-pro
# Paths are relative to this file's folder.
- name: depth-pro
  kind: predictions
  path: ../predictions/depth-pro
  how_to_make: "save Depth Pro's (apple/DepthPro-hf) predictions of the 480x640 views into it with the script in configs/probe_paper.yaml's comments"
  paper_row: DepthPro
  paper_dcs: 649.1
  paper_ccs: 15.97
- name: midas-dpt
  kind: predictions
  path: ../predictions/midas-dpt
  how_to_make: "save MiDaS/DPT's (transformers DPTForDepthEstimation) predictions of the 480x640 views into it with the script in configs/probe_paper.yaml's comments"
  paper_row: MiDaS
  paper_dcs: 670.2
  paper_ccs: 9.22
- name: depthfm
  kind: predictions
  path: ../predictions/depthfm
  how_to_make: "save DepthFM's (the depth-fm library) predictions of the 480x640 views into it with the script in configs/probe_paper.yaml's comments"
  paper_row: DepthFM
  paper_dcs: 2083
  paper_ccs: 101.3
