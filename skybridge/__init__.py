"""The Skybridge application: the ``skybridge`` command, its subcommands and the services they
run (``up``, the agent's train / fly / eval / service, the adapters' and recorder's commands).

It sits above every library package (``sim`` <- ``bridge`` <- ``agent`` / ``recordings``) and
nothing imports it: a library that needs another process starts ``python -m skybridge``.
"""
