"""Model weights bundled with matview (safetensors); see PROVENANCE.md for sources and licences."""
