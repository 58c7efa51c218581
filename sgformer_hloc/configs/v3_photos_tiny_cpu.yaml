# v3 campaign, stage 1 (CPU, one thread, about 60-80 minutes, resumable: rerun the same command).
# Fine-tunes v2.pt with real-world knowledge (MODEL_CARD.md lists every source and licence):
# - freely licensed photographs from Debian packages as homography / illumination pairs, beside
#   v2's photos, collected by
#     python -m sgformer_hloc.train.data.collect --from /usr/share/backgrounds /usr/share/wallpapers ... --out runs/photos_v3
# - real multi-view pairs labelled by DISK + LightGlue (RANSAC-verified), sparse coarse + fine GT:
#     python -m sgformer_hloc.train.data.teacher --images ../shared/data/phototourism_samples \
#         SCEAUX_CASTLE/images MONSTREE/full --window 6 --out runs/teacher_labels --teacher disk_lg
# - richer rendered town squares (more occluding boxes, more points of interest, 30 % night
#   renders) textured with the new photos (exact depth supervision).
#
#   python -m sgformer_hloc.train --config v3_photos_tiny_cpu          # -> runs/v3_photos_tiny_cpu/final.pt
#
# Same-budget control (v2's data, same init, steps and schedule): v3_control_tiny_cpu.
# scikit-image's photos and every reserved evaluation set stay out (benchmarks/accuracy.py).
base: homography_tiny_cpu_ft
output_dir: runs/v3_photos_tiny_cpu
init_weights: sgformer_hloc/weights/v2.pt
data:
  train:
    - type: homography
      images: runs/photos_v3
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 200
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: teacher
      labels: runs/teacher_labels
      img_resize: 320
      n_per_subset: 300
    - type: rendered
      dir: runs/v3_photos_tiny_cpu/rendered
      textures: runs/photos_v3
      num_scenes: 4
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      num_boxes: 9
      num_clusters: 6
      night_fraction: 0.3
      n_per_subset: 40
optim:
  lr: 2.0e-4
  warmup_steps: 100
train:
  max_steps: 3000
  max_minutes: 110
