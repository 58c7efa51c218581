# Control of disk_tiny_cpu: the same recipe (init v2.pt, data, schedule, stages, seed)
# without the stem (preset tiny), so that the difference between the two is the stem alone.
#
#   python -m sgformer_hloc.train --config disk_ctl_tiny_cpu   # one stage -> runs/disk_ctl_tiny_cpu/final.pt
base: v3_control_tiny_cpu
output_dir: runs/disk_ctl_tiny_cpu
init_weights: sgformer_hloc/weights/v2.pt
model:
  preset: tiny
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: rendered
      dir: runs/disk_rendered   # shared with the control: the same scenes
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
  max_steps: 4000
  stage_steps: 1000
  max_minutes: 150
  ckpt_every: 250
  val_every: 500
  campaign: campaign/disk_ctl_tiny_cpu.pt
