"""Neural network modules of PanoVLA: Gemma experts, SigLIP, panorama encoder, the full model."""
