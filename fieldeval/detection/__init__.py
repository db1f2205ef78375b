"""Learned and classical plant detection, and detector evaluation (Nasir et al. 2023, Table 5).

- :mod:`.model`, :mod:`.loss`, :mod:`.anchors`: a YOLO-style single-stage grid detector
  (S x S x (5B + C), Nasir's "Vision system" section), its loss and data-driven anchors.
- :mod:`.train`, :mod:`.augment`: CPU training (mosaic, flips, quarter turns, HSV, shadows,
  EMA, early stopping on validation mAP@50), deterministic for a seed.
- :mod:`.data`, :mod:`.scenes`: YOLO-format folders and logs with ground-truth boxes;
  scene-grouped validation splits and cross-validation folds.
- :mod:`.boxes`, :mod:`.infer`: letterboxing, decoding, confidence threshold, NMS (OpenCV).
- :mod:`.checkpoint`: model files = state dict + JSON header, read with weights_only.
- :mod:`.imported`: users' YOLOv5/YOLOv8-style models exported to ONNX or TorchScript.
- :mod:`.exg`: ExG + Otsu + components + merging on the ground (Zhou Eq 1-3), ``exg-otsu``.
- :mod:`.classical`: the improved ExG variant (leaf-sized opening, area/texture filters).
- :mod:`.metrics`, :mod:`.evaluate`: P, R, F1 (Nasir Eq 12-14), mAP@50 and mAP@50:95
  (pycocotools), FPS.
- :mod:`.detectors`: a detector from a name or a model file (Nasir Table 5 is built in
  :mod:`fieldeval.papers.nasir2023_table5`).
- the commands ``fieldeval detector train`` and ``fieldeval detector eval`` are in :mod:`fieldeval.commands.detection`.

Every detector is a callable ``image_bgr (H x W x 3 uint8) -> (n, 5) float array`` of
``x_min, y_min, x_max, y_max, score`` in pixel-edge coordinates of the image given, the
interface of :mod:`fieldeval.stages.detect`. Importing this package does not import torch.
"""
