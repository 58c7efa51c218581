# v3 campaign, the second stage of the fourth recipe (CPU, one thread, about 45 minutes,
# resumable): v3_real_ft_tiny_cpu's stage (v2's strong-viewpoint homographies of the 13 phototourism
# photos and v2's rendered scenes beside the teacher pairs, lr 1e-4, 1,500 steps) from
# v3_soup_tiny_cpu's final weights. The candidates fixed before any evaluation: the two final weights
# and the uniform averages (alpha 0.5) of each with its starting point (WiSE-FT):
#
#   python -m sgformer_hloc.train --config v3_soup_ft_tiny_cpu         # -> runs/v3_soup_ft_tiny_cpu/final.pt
#   python -m sgformer_hloc.train.soup runs/v3_soup_tiny_cpu/final.pt runs/v3_soup_ft_tiny_cpu/final.pt \
#       --out runs/v3_soup_ft_tiny_cpu/soup.pt
base: v3_real_ft_tiny_cpu
output_dir: runs/v3_soup_ft_tiny_cpu
init_weights: runs/v3_soup_tiny_cpu/final.pt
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
      dir: runs/v3_soup_ft_tiny_cpu/rendered
      textures: ../shared/data/phototourism_samples
      num_scenes: 3
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      n_per_subset: 50
train:
  max_minutes: 50
