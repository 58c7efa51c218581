# v3 campaign: the same-budget control of v3_photos_tiny_cpu. v2's data (homography_tiny_cpu_ft:
# 13 photos + 3 rendered scenes), the same init (v2.pt), optimizer, schedule and steps, so
# that the difference to v3_photos_tiny_cpu is the new data alone.
#
#   python -m sgformer_hloc.train --config v3_control_tiny_cpu         # -> runs/v3_control_tiny_cpu/final.pt
base: homography_tiny_cpu_ft
output_dir: runs/v3_control_tiny_cpu
init_weights: sgformer_hloc/weights/v2.pt
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: rendered
      dir: runs/v3_control_tiny_cpu/rendered
      textures: ../shared/data/phototourism_samples
      num_scenes: 3
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      n_per_subset: 50
optim:
  lr: 2.0e-4
  warmup_steps: 100
train:
  max_steps: 3000
  max_minutes: 110
