# python -m mirage_gsd world-study --study configs/world_study_selective.yaml --out runs/world_study_selective --jobs 1
# Selective GSD (docs/world_study/selective.md): keep the paint-versus-real difference the teacher already sees. Every variant
# is paired (a painting and its own twin in each illusion batch) and validated every 50 steps, so all
# trained steps are scored (with once-an-epoch validation, steps 155-200 of a 200-step budget were never seen).
# Measured table: docs/world_study/selective.md.
base: configs/quickstart.yaml
max_steps: 100  # cut from the first study's 200 to fit the 2 shared cores (see docs/world_study/selective.md)
val_every: 50
variants:
  - name: paired
    note: painting + own twin in every illusion batch (4 + 4), the baseline
    configs: [configs/world_study_paired.yaml]
  - name: difference
    note: paired + difference term 3.0 + objects term 0.5
    configs: [configs/world_study_selective_difference.yaml]
  - name: difference_gap
    note: difference + the feature-gap hinge (weight 1, keep >= 50% of the teacher's gap)
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml]
  - name: difference_gap_selective
    note: difference_gap, the checkpoint chosen by val/selective on the validation twins
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml]
    args: [--data.val_twins=true, --checkpoint.monitor=val/selective, --checkpoint.mode=min]
  - name: difference_gap_seed1
    note: difference_gap, seed 1 for the model (LoRA init, dropout, ring halves) and the data (crops, flips, jitter, batch order)
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml]
    args: [--seed_everything=1, --data.seed=1]
  - name: difference_gap_seed2
    note: difference_gap, seed 2 (model and data)
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml]
    args: [--seed_everything=2, --data.seed=2]
  - name: gap_decoder
    note: difference_gap + LoRA on the DPT neck and head convolutions too
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml, configs/ablations/lora_decoder.yaml]
  - name: gap_patch_embedding
    note: difference_gap + a fully trained patch embedding (LoRA on the encoder MLPs)
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml, configs/ablations/patch_embedding_unfrozen.yaml]
  - name: gap_share_1.5
    note: difference_gap with the hinge asking for 1.5x the teacher's gap (at 0.5 it went quiet once the student kept 117%)
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml]
    args: [--model.feature_gap_share=1.5]
  - name: difference_6_gap
    note: difference_gap with the difference term at 6 (3 in difference_gap)
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml]
    args: [--model.loss.init_args.weights.difference=6.0]
  - name: difference_6_decoder
    note: the two levers that moved selectivity at 100 steps together, the difference term at 6 and LoRA on the DPT neck and head
    configs: [configs/world_study_selective_difference.yaml, configs/world_study_selective_gap.yaml, configs/ablations/lora_decoder.yaml]
    args: [--model.loss.init_args.weights.difference=6.0]
