"""First-frame keypoint annotation of recordings: ``dexknot annotate RECORDINGS_DIR``.

``recordings`` (discovery, first frames, atomic writes), ``proposals`` (encoder proposals and
their measurement), ``importers`` (COCO / LabelMe), ``server`` (the local web page's server);
the page itself is ``static/`` (no external resources: it runs without internet).
"""
