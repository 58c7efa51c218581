# v3 campaign: the teacher pairs grown to >= 2,000 (CPU, one thread, resumable). From v2.pt:
# v3_mvctl_tiny_cpu's data (v2's stage-2 homographies and rendered scenes) plus the teacher-labelled
# real pairs of the training scenes (400 of each epoch's 1,450 samples, as the many-view source of
# v3_mv_tiny_cpu). Same steps, seed and schedule as the control. The labels (MODEL_CARD.md names
# every scene, its source, licence and how its photos were extracted):
#     python -m sgformer_hloc.train.data.teacher --teacher aliked_lg --resize-max 640 --max-keypoints 1024 \
#         --out runs/teacher_labels_2k --window 10 --images SEQUENCES... (then, all pairs: --images SMALL_SCENES...)
#   (the exact folders of each call are in MODEL_CARD.md; a rerun with more folders extends the labels)
#
#   python -m sgformer_hloc.train --config v3_teacher2k_tiny_cpu      # -> runs/v3_teacher2k_tiny_cpu/final.pt
base: v3_mvctl_tiny_cpu
output_dir: runs/v3_teacher2k_tiny_cpu
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: rendered
      dir: runs/v3_teacher2k_tiny_cpu/rendered
      textures: ../shared/data/phototourism_samples
      num_scenes: 3
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      n_per_subset: 50
    - type: teacher
      labels: runs/teacher_labels_2k
      img_resize: 320
      n_per_subset: 400
