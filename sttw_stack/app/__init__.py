"""The application floor: the composition root (:mod:`sttw_stack.app.run`), the plug-in table,
the ``sttw`` command (one module per command in :mod:`sttw_stack.app.commands`), replay,
tuning, run summaries and plots. The only place that knows every concrete part.
"""
