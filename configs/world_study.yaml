# python -m mirage_gsd world-study --study configs/world_study.yaml --out runs/world_study --jobs 2
# Every variant fitted for max_steps on the same world and teacher, tested on the held-out scenes;
# each variant's overlays (and args) go on top of `base`. Measured table: docs/world_study.md.
base: configs/quickstart.yaml
max_steps: 200  # the quickstart's 3 epochs
variants:
  - name: paper
    note: the paper's recipe at quickstart scale
  - name: no_nkp
    note: ablation, no non-hallucination preservation outside the ROI
    configs: [configs/ablations/no_nkp.yaml]
  - name: no_hkr
    note: ablation, no curvature / plane pull inside the ROI
    configs: [configs/ablations/no_hkr.yaml]
  - name: seam_margin
    note: seam/edge terms free next to the ROI
    configs: [configs/ablations/seam_margin.yaml]
  - name: fit_margin
    note: ring planes fitted 3 px out, past the teacher's blur
    configs: [configs/ablations/fit_margin.yaml]
  - name: lora_attention
    note: LoRA on the attention projections too
    configs: [configs/ablations/lora_attention.yaml]
  - name: lora_r64
    note: LoRA rank 64 (alpha 128)
    configs: [configs/ablations/lora_r64.yaml]
  - name: lr_high
    note: learning rate 1e-2 (3.3x)
    configs: [configs/ablations/lr_high.yaml]
  - name: paired
    note: painting + own twin in every illusion batch (4 + 4)
    configs: [configs/world_study_paired.yaml]
  - name: paired_b16
    note: paired with 8 paintings + 8 twins a batch (as many paintings a step as the paper)
    configs: [configs/world_study_paired.yaml]
    args: [--data.batch_size=16]
  - name: paired_objects
    note: paired, and the teacher kept on every real-object pixel (objects term)
    configs: [configs/world_study_paired_objects.yaml]
  - name: paired_objects_capacity
    note: paired + objects term, 8 + 8 a batch, LoRA r64 on attention and MLPs
    configs: [configs/world_study_paired_objects.yaml, configs/ablations/lora_r64.yaml]
    args: [--data.batch_size=16, --model.lora.include_attention=true]
  - name: paired_objects_probe
    note: paired + objects term + a training-only paint-vs-real probe on the student's features
    configs: [configs/world_study_paired_objects.yaml, configs/world_study_paint_probe.yaml]
  - name: paired_b16_probe
    note: paired 8 + 8 a batch + the training-only paint-vs-real probe (no objects term)
    configs: [configs/world_study_paired.yaml, configs/world_study_paint_probe.yaml]
    args: [--data.batch_size=16]
  - name: lr_high_r64
    note: the two capacity levers together (lr 1e-2, LoRA r64)
    configs: [configs/ablations/lr_high.yaml, configs/ablations/lora_r64.yaml]
