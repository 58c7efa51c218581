# v3 campaign, third recipe (CPU, one thread, 95 minutes at 2.4 s/step, resumable: rerun the same command).
# One stage from v2.pt that mixes, from its first step, what the two earlier v3 stages pulled
# apart: v2's stage-2 data (strong-viewpoint homographies of the 13 phototourism photos: the
# temple / maupertuis accuracy of v2) beside the teacher pairs (real multi-view geometry: the
# MegaDepth gain of v3_real), with the Debian photos and the richer renders as in v3_real. lr 1.5e-4
# (v3_real 2e-4; v3_real_ft kept v2's temple accuracy at 1e-4), 2,400 steps.
#     python -m sgformer_hloc.train.data.collect ... --out runs/photos_v3          # see v3_real_tiny_cpu
#     python -m sgformer_hloc.train.data.teacher ... --out runs/teacher_labels     # see v3_real_tiny_cpu
#
#   python -m sgformer_hloc.train --config v3_mix_tiny_cpu             # -> runs/v3_mix_tiny_cpu/final.pt
base: v3_real_tiny_cpu
output_dir: runs/v3_mix_tiny_cpu
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: homography
      images: runs/photos_v3
      size: 256
      n_per_subset: 200
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: teacher
      labels: runs/teacher_labels
      img_resize: 320
      n_per_subset: 500
    - type: rendered
      dir: runs/v3_mix_tiny_cpu/rendered
      textures: runs/photos_v3
      num_scenes: 4
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      num_boxes: 9
      num_clusters: 6
      night_fraction: 0.3
      n_per_subset: 25    # per scene x overlap bin: 12 subsets, 300 pairs per epoch
optim:
  lr: 1.5e-4
  warmup_steps: 100
train:
  max_steps: 2400
  max_minutes: 95
  ckpt_every: 500
