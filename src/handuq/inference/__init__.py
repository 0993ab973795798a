"""Using a trained model: loaded from a checkpoint (:mod:`.loading`), on images (:mod:`.images`),
over a dataset (:mod:`.datasets`), drawn as an overlay (:mod:`.overlay`) and exported to ONNX
(:mod:`.onnx_export`)."""
