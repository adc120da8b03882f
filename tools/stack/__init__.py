"""The local stack, the five services as local processes (`att stack up|down|status`, `att serve NAME`).

``config``: ports and each service's configuration; ``artifacts``: the checkpoint and bundle served;
``supervisor``: the processes, stack.json and status; ``cli``: the ``stack`` and ``serve`` commands.
"""
