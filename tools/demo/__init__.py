"""`att demo`: the whole loop on this machine, stage by stage, into one folder with an index page.

config (DemoConfig), runner (stage records, caching by configuration hash, progress, child processes),
stages (the demo's stages), results (figures read back from the stages' outputs), page (index.md / index.html
from the Jinja2 templates in templates/), cli (``register`` for `att demo`).
"""
