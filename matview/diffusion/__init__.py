"""Diffusion: the U-Net (`network`), the noise schedule (`schedule`), the v-parameterisation
(`denoiser`), samplers (`samplers`), checkpoints and the embedded models (`models`) and the
converter of the official MatFusion checkpoints (`weights_import`)."""
