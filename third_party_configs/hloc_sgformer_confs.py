"""SGFormer confs for hloc's ``match_dense`` (standalone copy of ``sgformer_hloc.confs``).

For hloc users who keep their own conf files::

    import sgformer_hloc.hloc_plugin; sgformer_hloc.hloc_plugin.register()
    from hloc import match_dense
    from hloc_sgformer_confs import confs        # this file
    match_dense.main(confs["sgformer_aachen"], pairs, images, export_dir=outputs)

``weights``: "demo" (shipped with sgformer_hloc), a checkpoint path, or None (random, tests only).
``preset`` None takes the preset stored in the checkpoint. Kept identical to
``sgformer_hloc.confs`` (tests/test_dense.py checks it); the JSON twin is hloc_sgformer_confs.json.
"""

_model = {"name": "sgformer", "weights": "demo", "preset": None, "match_threshold": 0.2,
          "max_num_matches": None,
          "rotation_search": 1}  # 4: also match each pair turned by 90/180/270 deg (aerial; about 1.9x the time)
_preprocessing = {"grayscale": True, "resize_max": 1024, "dfactor": 16}

confs = {
    # best quality, many keypoints: small scenes
    "sgformer": {"output": "matches-sgformer", "model": dict(_model),
                 "preprocessing": dict(_preprocessing), "max_error": 1, "cell_size": 1},
    # 8-px cells with 2-px sub-bins: large scenes (Aachen)
    "sgformer_aachen": {"output": "matches-sgformer_aachen", "model": dict(_model),
                        "preprocessing": dict(_preprocessing), "max_error": 2, "cell_size": 8},
    # assign dense matches to given keypoints (features_ref, e.g. SuperPoint)
    "sgformer_superpoint": {"output": "matches-sgformer_superpoint", "model": dict(_model),
                            "preprocessing": dict(_preprocessing), "max_error": 4, "cell_size": 4},
}
