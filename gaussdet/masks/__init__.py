"""2D instance masks for grouping, in LangSplat's ``<image stem>_s.npy`` layout.

Each file is float32 [4, H, W]: layers default, s, m, l; values are global mask ids
(layer k's ids follow layer k-1's), -1 = no mask. Sources: SAM automatic masks
(``gaussdet.masks.sam``, optional extra), a weight-free classical segmenter
(``gaussdet.masks.classical``), existing ``language_features/`` folders from LangSplat,
LaGa or OpenGaussian preprocessing, and the synthetic benchmark's simulated masks.
"""

from gaussdet.masks.langsplat import LEVELS, MaskSet, load_masks, write_mask_file

__all__ = ["LEVELS", "MaskSet", "load_masks", "write_mask_file"]
