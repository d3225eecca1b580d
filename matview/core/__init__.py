"""The floor of the package: concepts every layer shares and that import nothing above them
(`variants`: the model variants; `geometry`: camera, display and exposure constants)."""
