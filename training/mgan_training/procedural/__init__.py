"""Procedural SVBRDF synthesizer: physically coherent random materials for training.

Every family builds a height field in centimetres over a patch of random physical width, and
derives the normals from it (:func:`normals_from_height`), so relief and shading agree at any
resolution. Albedo, roughness and specular are made from the same structure: grout and mortar
are recessed, rougher and (through a cavity term) darker; scratches raise the roughness and cut
grooves; metals have a near-black diffuse albedo and a coloured Schlick F0 from a table of
measured metals; dielectrics have a grey F0 of 0.02-0.06. The result is encoded with
:func:`mgan_runtime.maps.encode` into the 9-channel map tensor (float32 ``[9, S, S]`` in
[-1, 1]).

Noise comes from random spectra shaped in the Fourier domain (one inverse FFT per field, several
fields per call), anisotropic where a family needs streaks; cellular patterns from OpenCV's
labelled distance transform. Everything draws from the ``np.random.Generator`` it is given: the
same seed gives the same bytes. This module imports numpy and OpenCV only (no torch), so data
workers and tools can use it cheaply. The materials are not tileable.

Pixel coordinates inside this module are image coordinates (column right, row down); only
:func:`normals_from_height` converts to the maps' frame (+y up).
"""

from __future__ import annotations

from .fields import (  # noqa: F401
    noise_fields,
    normals_from_height,
)
from .materials import (  # noqa: F401
    DIELECTRIC_FAMILIES,
    FAMILIES,
    METAL_F0,
    METAL_FAMILIES,
    MIXED_FAMILIES,
    Material,
)
from .synth import (  # noqa: F401
    choose_family,
    sample_material,
    synthesize,
    synthesize_material,
)
