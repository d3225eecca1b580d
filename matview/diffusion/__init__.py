"""Diffusion: the U-Net (`network`), the noise schedule (`schedule`), the v-parameterisation
(`denoiser`), samplers (`samplers`) and condition tensors per variant (`conditions`)."""
