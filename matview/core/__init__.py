"""The floor of the package, imported by every layer above and importing none of them:
`variants` (the model variants), `geometry` (camera, display and exposure constants), `maps`
(the SVBRDF tensor and its maths), `io` (image files, atomic writes), `materials` (material
folders and importers), `export` (glTF / MaterialX), `defaults` (shared defaults, no heavy
imports) and `demo` (the bundled sample)."""
