"""assistlab: shared-autonomy studies on a modal-control grid world.

The pure engine lives in :mod:`server.engine`; the web study, training jobs,
admin tools and bots are thin adapters around it.
"""

__version__ = "0.1.0"
