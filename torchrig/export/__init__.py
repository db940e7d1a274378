"""Export of the converted rig: ``rig.glb`` (glTF 2.0), ``controller.onnx`` and ``rig.json``.

Submodules are imported where used (``from torchrig.export.gltf import write_rig_glb``) so that
importing one exporter does not pull in the others.
"""
