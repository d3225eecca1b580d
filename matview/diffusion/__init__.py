"""Diffusion: the U-Net (`network`), the noise schedule (`schedule`), the v-parameterisation
(`denoiser`), samplers (`samplers`), checkpoints and the embedded models (`models`), the
converter of the official MatFusion checkpoints (`weights_import`, with `release` for the
archives as downloaded and `flax_import` for the JAX format) and the installed models by name
(`model_store`)."""
