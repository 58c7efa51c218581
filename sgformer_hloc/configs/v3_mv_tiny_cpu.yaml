# v3 campaign: real pairs supervised by many-view models (CPU, one thread, resumable). From v2.pt
# v2: v3_mvctl_tiny_cpu's data (v2's stage-2 homographies and rendered scenes) plus pairs whose
# correspondences are the shared 3D points of COLMAP models of the training scenes (points seen in
# >= 3 views, reprojection error <= 1 px; 400 of each epoch's 1,450 samples). Same steps, seed and
# schedule as the control. The labels (MODEL_CARD.md names every scene and its licence):
#     python -m pipelines.reconstruct --images TRAIN/SCENE/images --outputs runs/sfm_train/SCENE --matcher sift
#     python -m sgformer_hloc.train.data.multiview --model runs/sfm_train/SCENE TRAIN/SCENE/images [...] \
#         --out runs/multiview_labels
#
#   python -m sgformer_hloc.train --config v3_mv_tiny_cpu             # -> runs/v3_mv_tiny_cpu/final.pt
base: v3_mvctl_tiny_cpu
output_dir: runs/v3_mv_tiny_cpu
data:
  train:
    - type: homography
      images: ../shared/data/phototourism_samples
      size: 256
      n_per_subset: 600
      viewpoint: {rotation_deg: 30, scale: [0.6, 1.7], perspective: 0.18, translation: 0.1, crop: [0.35, 1.0]}
    - type: rendered
      dir: runs/v3_mv_tiny_cpu/rendered
      textures: ../shared/data/phototourism_samples
      num_scenes: 3
      num_images: 24
      image_size: [320, 240]
      img_resize: 256
      n_per_subset: 50
    - type: multiview
      labels: runs/multiview_labels
      img_resize: 320
      n_per_subset: 400
