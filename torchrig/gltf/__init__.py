"""The glTF 2.0 wire format, torch-free (numpy + pygltflib + stdlib): one implementation for every side.

- :mod:`torchrig.gltf.components`: component-type and accessor-type tables.
- :mod:`torchrig.gltf.reader`: :class:`~torchrig.gltf.reader.GltfFile` opens a ``.glb`` (own GLB chunk
  parser) or ``.gltf``, resolves buffers (confined to the asset's folder) and decodes checked accessors.
- :mod:`torchrig.gltf.nodes`: node tree walks (parents, cycle check, depth levels), node TRS vectors,
  the two numpy rotation helpers an engine-side reader needs.
- :mod:`torchrig.gltf.writer`: one binary buffer with aligned bufferViews/accessors, GLB chunks.

Used by the source reader (:mod:`torchrig.io.gltf`), the exporter (:mod:`torchrig.export.gltf`) and the
runtime reader (:mod:`torchrig.rig_glb`). Importing this package never imports torch
(``tests/test_runtime.py`` checks it in a subprocess).
"""
