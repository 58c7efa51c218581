# CPU demo recipe, stage 2 (v2.pt): fine-tunes stage 1 (homography_tiny_cpu, run first) on
# harder viewpoints -- HPatches-v-like ranges: in-plane rotation to 30 deg, zoom 0.6-1.7, corner
# jitter 18 % -- and on more up-sampled (blurrier) crops, with the same data mix. One thread; about
# 100 minutes on a 2-core CPU shared with one other single-thread job.
#
#   python -m sgformer_hloc.train --config homography_tiny_cpu        # stage 1 -> runs/homography_tiny_cpu/final.pt
#   python -m sgformer_hloc.train --config homography_tiny_cpu_ft     # stage 2 -> runs/homography_tiny_cpu_ft/final.pt
base: homography_tiny_cpu
output_dir: runs/homography_tiny_cpu_ft
init_weights: runs/homography_tiny_cpu/final.pt
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: rendered
      dir: runs/homography_tiny_cpu/rendered   # the scenes stage 1 rendered
      textures: ../shared/data/phototourism_samples
      num_scenes: 3
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      n_per_subset: 50
optim:
  lr: 3.0e-4
  warmup_steps: 100
train:
  max_steps: 5000
  max_minutes: 105
