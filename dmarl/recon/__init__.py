"""dmarl.recon: COLMAP models from recordings, scored against the true scene.

Modules, one per stage or concern (only ``colmap`` imports pycolmap):

- ``data``: inputs, options and results (plain dataclasses);
- ``pairs``: which pictures to match (exhaustive, spatial, sequential; pure numpy);
- ``colmap``: the pycolmap stages (extraction, matching, triangulation, SfM, dense);
- ``mvs``: CPU densification of known-pose models (numpy, scipy);
- ``pipeline``: ``reconstruct(images, intrinsics, out_dir, options)`` runs the stages;
- ``scoring``: precision / completeness / F-score, Umeyama alignment (pure numpy);
- ``truth``: the seen true surface of a simulated scene;
- ``ply``: binary PLY point clouds;
- ``recording``: a recording in, ``<stem>.colmap/``, ``<stem>.ply``, ``<stem>.recon.json`` out;
- ``batch``: ``--all``: every recording of a folder, skipping up-to-date models.

See docs/reconstruct.md.
"""
