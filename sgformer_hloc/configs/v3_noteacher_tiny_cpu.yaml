# v3 campaign, ablation of v3_real_tiny_cpu: the same recipe without the teacher-labelled real
# pairs (photographs, phototourism and the richer renders only), so that the model card can say
# what the teacher pairs add at the same steps.
#
#   python -m sgformer_hloc.train --config v3_noteacher_tiny_cpu       # -> runs/v3_noteacher_tiny_cpu/final.pt
base: v3_real_tiny_cpu
output_dir: runs/v3_noteacher_tiny_cpu
data:
  train:
    - type: homography
      images: runs/photos_v3
      size: 256
      n_per_subset: 400
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 100
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: rendered
      dir: runs/v3_noteacher_tiny_cpu/rendered
      textures: runs/photos_v3
      num_scenes: 4
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      num_boxes: 9
      num_clusters: 6
      night_fraction: 0.3
      n_per_subset: 100
