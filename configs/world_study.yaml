# python -m mirage_gsd world-study: every variant fitted for max_steps on the same world and teacher,
# tested on the held-out scenes; each variant's overlays go on top of `base`.
base: configs/quickstart.yaml
max_steps: 200  # the quickstart's 3 epochs
variants:
  - name: paper
    note: the paper's recipe at quickstart scale
  - name: paired
    note: painting + own twin in every illusion batch
    configs: [configs/world_study_paired.yaml]
  - name: paired_b16
    note: paired with 8 paintings + 8 twins a batch (as many paintings a step as the paper)
    configs: [configs/world_study_paired.yaml]
    args: [--data.batch_size=16]
  - name: seam_margin
    note: seam/edge terms free next to the ROI
    configs: [configs/ablations/seam_margin.yaml]
  - name: fit_margin
    note: ring planes fitted 3 px out, past the teacher's blur
    configs: [configs/ablations/fit_margin.yaml]
  - name: paired_objects
    configs: [configs/world_study_paired_objects.yaml]
  - name: lora_attention
    configs: [configs/ablations/lora_attention.yaml]
  - name: lr_high
    configs: [configs/ablations/lr_high.yaml]
  - name: lora_r64
    configs: [configs/ablations/lora_r64.yaml]
  - name: no_nkp
    configs: [configs/ablations/no_nkp.yaml]
  - name: no_hkr
    configs: [configs/ablations/no_hkr.yaml]
