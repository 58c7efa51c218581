# v3 campaign, the many-view source's control (CPU, one thread, resumable: rerun the same command).
# From v2.pt, v2's stage-2 data only (strong-viewpoint homographies of the 13 phototourism
# photos, v2's rendered scenes) at a low learning rate: what the steps alone do. v3_mv_tiny_cpu is
# this recipe plus the many-view pairs, at the same steps, seed and schedule (MODEL_CARD.md).
#
#   python -m sgformer_hloc.train --config v3_mvctl_tiny_cpu          # -> runs/v3_mvctl_tiny_cpu/final.pt
base: homography_tiny_cpu_ft
output_dir: runs/v3_mvctl_tiny_cpu
init_weights: sgformer_hloc/weights/v2.pt
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: rendered
      dir: runs/v3_mvctl_tiny_cpu/rendered
      textures: ../shared/data/phototourism_samples
      num_scenes: 3
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      n_per_subset: 50
optim:
  lr: 1.0e-4
  warmup_steps: 30
train:
  max_steps: 300    # 6-7 s/step on a 2-core machine whose one-thread matmul measured 15-23 GFLOP/s
  max_minutes: 45
  ckpt_every: 100
  val_every: 100
  plot_every: 100
