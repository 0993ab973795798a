"""Using a trained model: on images (:mod:`.images`), over a dataset (:mod:`.datasets`), drawn as
an overlay (:mod:`.overlay`) and exported to ONNX (:mod:`.onnx_export`)."""
