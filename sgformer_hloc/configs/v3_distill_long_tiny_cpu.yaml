# v3 campaign: a second, longer stage of the dense-distillation recipe (CPU, one thread, resumable).
# v3_distill_tiny_cpu was the best 300-step candidate on the validation set (pooled AUC@10 +2.4 over
# v2, interval [-0.4, +5.3]: not decided); this stage goes on from its final weights for 600 more
# steps (900 from v2 in all) on the same data and loss, with a new seed so that the draws differ
# from the first stage's. Needs the first stage first:
#
#   python -m sgformer_hloc.train --config v3_distill_tiny_cpu        # -> runs/v3_distill_tiny_cpu/final.pt
#   python -m sgformer_hloc.train --config v3_distill_long_tiny_cpu   # -> runs/v3_distill_long_tiny_cpu/final.pt
base: v3_distill_tiny_cpu
output_dir: runs/v3_distill_long_tiny_cpu
init_weights: runs/v3_distill_tiny_cpu/final.pt
seed: 67
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: rendered
      dir: runs/v3_distill_tiny_cpu/rendered   # the scenes the first stage rendered
      textures: ../shared/data/phototourism_samples
      num_scenes: 3
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      n_per_subset: 50
train:
  max_steps: 600
  max_minutes: 70
