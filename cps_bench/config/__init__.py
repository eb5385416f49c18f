"""The configuration: the typed schema and its composition (``schema``), the bases and
checks of the component schemas (``base``), the registries of components (``registry``)
and the training distribution and evaluation scenarios (``scenarios``). Imports no env code.
"""
