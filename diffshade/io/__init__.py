"""Input and output around the renderer: image files (``images``, ``ds.imageio``), error measures
(``metrics``, ``ds.metrics``) and JSON result files (``results``)."""

from . import images as images, metrics as metrics, results as results
from .images import (
    EXTENSIONS as EXTENSIONS,
    atomic_output as atomic_output,
    check_extension as check_extension,
    read_image as read_image,
    srgb_decode as srgb_decode,
    srgb_encode as srgb_encode,
    to_srgb8 as to_srgb8,
    write_figure as write_figure,
    write_image as write_image,
)
from .metrics import ImageErrors as ImageErrors, image_errors as image_errors, interior_mask as interior_mask, scene_interior_mask as scene_interior_mask
from .results import json_ready as json_ready, write_json as write_json
