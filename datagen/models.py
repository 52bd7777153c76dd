"""The catalogue's named objects as :class:`ObjectModel` for rendering and training.

Each is loaded from its own GLB bytes (:mod:`vipose.objects`), so it is exactly
what a client sending those bytes to the service gets, with the same content
hash. Here, not in :mod:`vipose.objects`, because loading needs the vision core's
meshes and the service imports the catalogue.
"""

from __future__ import annotations

import functools

from vipose.objects.builtin import BUILTIN_OBJECTS, builtin_glb
from vipose.objects.procedural import (
    PLAIN_PREFIX,
    PROCEDURAL_PREFIX,
    THIN_PREFIX,
    is_plain,
    is_procedural,
    is_thin,
    plain_glb,
    procedural_glb,
    procedural_seed,
    thin_glb,
)
from vipose.service.vision.meshes import ObjectModel, load_mesh

__all__ = ["builtin_model", "named_model", "plain_model", "procedural_model", "thin_model"]


@functools.lru_cache(maxsize=32)
def builtin_model(name: str, face_budget: int = 4000) -> ObjectModel:
    """The built-in object ``name`` (cached per name and budget)."""
    return load_mesh(builtin_glb(name), file_type="glb", name=name, face_budget=face_budget)


@functools.lru_cache(maxsize=256)
def procedural_model(seed: int, face_budget: int = 4000) -> ObjectModel:
    """The object ``procedural:<seed>`` (cached per seed and budget)."""
    return load_mesh(procedural_glb(seed), file_type="glb",
                     name=f"{PROCEDURAL_PREFIX}{seed}", face_budget=face_budget)


@functools.lru_cache(maxsize=256)
def plain_model(seed: int, face_budget: int = 4000) -> ObjectModel:
    """The object ``plain:<seed>`` (cached per seed and budget): the procedural
    geometry in the procedural vertex colours any uncoloured mesh gets; no
    "no colour" warning, since none is wanted."""
    return load_mesh(plain_glb(seed), file_type="glb", name=f"{PLAIN_PREFIX}{seed}",
                     face_budget=face_budget, warn_uncoloured=False)


@functools.lru_cache(maxsize=256)
def thin_model(seed: int, face_budget: int = 4000) -> ObjectModel:
    """The object ``thin:<seed>`` (cached per seed and budget)."""
    return load_mesh(thin_glb(seed), file_type="glb", name=f"{THIN_PREFIX}{seed}",
                     face_budget=face_budget)


def named_model(name: str) -> ObjectModel:
    """The model of a built-in, procedural, plain or thin object name.

    Raises:
        KeyError: neither a built-in name, ``procedural:<seed>``, ``plain:<seed>`` nor
            ``thin:<seed>``.
    """
    if name in BUILTIN_OBJECTS:
        return builtin_model(name)
    if is_procedural(name):
        return procedural_model(procedural_seed(name))
    if is_plain(name):
        return plain_model(procedural_seed(name))
    if is_thin(name):
        return thin_model(procedural_seed(name))
    raise KeyError(f"unknown object {name!r}: not a built-in ({', '.join(BUILTIN_OBJECTS)}), "
                   f"procedural:<seed>, plain:<seed> nor thin:<seed>")
