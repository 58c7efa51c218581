# v3 campaign, fourth recipe (CPU, one thread, about 90 minutes at 2.4 s/step, resumable: rerun the
# same command). v3_real_tiny_cpu's data and optimiser (the only v3 stage that moved the MegaDepth
# pair: teacher pairs at a 26 % share), cosine over 2,200 steps (v3_real: 3,000 on a faster
# machine), then the shipped candidate is the uniform average of these weights and v2's
# (WiSE-FT, alpha 0.5 fixed before any evaluation): every v3 fine-tune of v2 so far traded the
# temple / maupertuis accuracy of v2's long homography stage for the teacher's outdoor geometry,
# and averaging a fine-tune with its start point is the standard way to keep both.
#     python -m sgformer_hloc.train.data.collect ... --out runs/photos_v3          # see v3_real_tiny_cpu
#     python -m sgformer_hloc.train.data.teacher ... --out runs/teacher_labels     # see v3_real_tiny_cpu
#
#   python -m sgformer_hloc.train --config v3_soup_tiny_cpu            # -> runs/v3_soup_tiny_cpu/final.pt
#   python -m sgformer_hloc.train.soup sgformer_hloc/weights/v2.pt runs/v3_soup_tiny_cpu/final.pt \
#       --out runs/v3_soup_tiny_cpu/soup.pt                             # alpha 0.5
base: v3_real_tiny_cpu
output_dir: runs/v3_soup_tiny_cpu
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
    - type: teacher
      labels: runs/teacher_labels
      img_resize: 320
      n_per_subset: 600
    - type: rendered
      dir: runs/v3_soup_tiny_cpu/rendered
      textures: runs/photos_v3
      num_scenes: 4
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      num_boxes: 9
      num_clusters: 6
      night_fraction: 0.3
      n_per_subset: 100
train:
  max_steps: 2200
  max_minutes: 100
  ckpt_every: 500
