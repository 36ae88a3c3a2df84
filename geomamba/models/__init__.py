"""Drop-in world models: one file per model, each a ``geomamba.world_model.WorldModel`` subclass
decorated with ``@register_model("name")``. The registry imports every module here on its first
lookup, so a new in-tree model is its file (and its test); ``--set model=name`` trains it and
``goinav eval --checkpoint`` plans with it. Models outside the repository register through the
``goinav.models`` entry point instead (see ``geomamba.world_model``).
"""
