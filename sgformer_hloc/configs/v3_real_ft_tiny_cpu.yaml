# v3 campaign, a short second stage (CPU, one thread, about 35 minutes, resumable) from
# v3_real_tiny_cpu: v2's stage-2 data (strong-viewpoint homographies of the 13 phototourism photos,
# v2's rendered scenes) back beside the teacher pairs, at half the learning rate, to find out whether
# the temple / maupertuis accuracy of v2 comes back while the MegaDepth gain of the teacher stays.
#
#   python -m sgformer_hloc.train --config v3_real_ft_tiny_cpu         # -> runs/v3_real_ft_tiny_cpu/final.pt
base: v3_real_tiny_cpu
output_dir: runs/v3_real_ft_tiny_cpu
init_weights: runs/v3_real_tiny_cpu/final.pt
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: teacher
      labels: runs/teacher_labels
      img_resize: 320
      n_per_subset: 300
    - type: rendered
      dir: runs/v3_real_ft_tiny_cpu/rendered
      textures: ../shared/data/phototourism_samples
      num_scenes: 3
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      n_per_subset: 50
optim:
  lr: 1.0e-4
  warmup_steps: 50
train:
  max_steps: 1500
  max_minutes: 40
  ckpt_every: 500
