# v3 campaign, second recipe (CPU, one thread, about 100 minutes, resumable: rerun the same command).
# v3_photos_tiny_cpu's sources with twice the teacher pairs per epoch: the teacher labels add the
# Lund street sequence of OpenSfM's repository to phototourism, Sceaux castle and Monstree, and
# teacher pairs are 600 of every epoch's 2,300 (v3_photos: 300 of 1,580; the rendered entry's 100 is
# per scene x overlap bin, 12 subsets); the photographs are v3_photos'
# (MODEL_CARD.md lists every source and licence):
#     python -m sgformer_hloc.train.data.collect --from /usr/share/backgrounds ... --out runs/photos_v3
#     python -m sgformer_hloc.train.data.teacher --images ../shared/data/phototourism_samples \
#         SCEAUX_CASTLE/images MONSTREE/full OPENSFM/data/lund/images --window 6 \
#         --out runs/teacher_labels --teacher disk_lg
#
#   python -m sgformer_hloc.train --config v3_real_tiny_cpu            # -> runs/v3_real_tiny_cpu/final.pt
#
# Same init (v2.pt), optimizer and schedule as v3_photos_tiny_cpu and v3_control_tiny_cpu.
base: v3_photos_tiny_cpu
output_dir: runs/v3_real_tiny_cpu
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
      dir: runs/v3_real_tiny_cpu/rendered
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
  max_steps: 3000
  max_minutes: 120
  ckpt_every: 500
