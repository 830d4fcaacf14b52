# The mirage mask on both views: designs of the mask, each fitted on its seeds from
# configs/mask_world.yaml, its gate chosen by `mask-gate` on the validation scenes (both views, the DCS
# limit twice the flat answer's), then `mask-study` on the held-out scenes. The shipped mask is chosen
# among every design and seed by the validation figures alone (mirage_gsd/experiments/studies/mask_views.py):
#   python -m mirage_gsd mask-views --study configs/mask_views.yaml --out runs/mask_views --jobs 2
# (after `make demo`, which renders data/world and trains the student the mask gates). A design's
# `args` are fit options (LightningCLI); `from` reuses another design's fits with `scales` changed
# (the scales the trained mask looks at an image at: an inference option, nothing is refitted); a
# design's own `seeds` replace the study's (a design measured on fewer seeds says so in its row).
ckpt_path: runs/quickstart/checkpoints/gsd-epoch=0-step=77.ckpt
world: data/world
size: [96, 128]
config: configs/mask_world.yaml
seeds: [1337, 2, 1]
designs:
  - name: views_as_they_come   # the first shipped config: full and crop views as they come
    args: []
  - name: views_multiscale     # the same masks, looking at every image at its scale and at half of it
    from: views_as_they_come
    scales: [1.0, 0.5]
  - name: zoom                 # scale augmentation: crops zoomed out towards the full view's scale, full views in
    args: ["--model.zoom_out=0.5", "--model.zoom_in=0.25"]
    seeds: [1]                 # one seed, for time on a 2-core machine (a fit is about 25 CPU-minutes)
  - name: zoom_multiscale      # the zoom mask, looking at every image at its scale and at half of it
    from: zoom
    scales: [1.0, 0.5]
    seeds: [1]
# optional: `draws` (bootstrap draws of the intervals, 1000) and `gate_grid` (thresholds, dilations,
# sigmas, hard, shares: narrows mask-gate's grid of candidate gates, for a quick look)
