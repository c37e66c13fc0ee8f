"""Adapters for the paper's benchmarks, reading each dataset as users download it.

Each adapter returns train and test :class:`~stages.datasets.views.View` lists (cam_from_world poses, pycolmap
cameras at the image files' own resolution) and :func:`write_layout` turns them into a gsvisloc scene folder:
``images/`` (links to the originals), ``sparse/0`` (training views, COLMAP text, the input layout of INRIA
3DGS training), ``sparse_test/0``, ``queries_with_intrinsics.txt``, ``gt_{train,test}.txt`` and
``dataset.json``. Put the 3DGS trained on that folder at ``scene.ply`` and it is a ``--scenes`` spec for
``gsvisloc train`` and its query list and ground truth feed ``gsvisloc localize``/``evaluate``.
"""
from .cambridge import read_cambridge_hloc, read_cambridge_original
from .layout import Adapted, write_layout
from .scannetpp import read_scannetpp
from .sevenscenes import read_7scenes

__all__ = ["Adapted", "read_7scenes", "read_cambridge_hloc", "read_cambridge_original", "read_scannetpp",
           "write_layout"]
