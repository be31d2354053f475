"""A user's own fusion model, outside the fuseseg package: what the README's plug-in recipe describes.

The application finds it by its import path, ``model.variant=my_fusion.models:TwoLevelFusion``, with this folder's
parent (``tests/plugin``) on ``sys.path``; no file of fuseseg names it.
"""
