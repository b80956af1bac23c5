"""The researcher's side: admin API, console, export (docs/api.md, docs/console.md).

Every route here depends on :data:`server.admin.auth.ReadDep` or
:data:`~server.admin.auth.WriteDep`.
"""
