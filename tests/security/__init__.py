"""Issue 17, "Security" (docs/reliability.md): the checks behind its four promises.

- ``test_no_listening_socket.py``: no command opens a listening socket unless asked (the watch
  is :mod:`tests.security.netwatch`);
- ``test_names_stay_in_their_folders.py``: session, subject and camera names cannot escape
  their folders;
- ``test_safe_loads.py``: model and checkpoint files load without pickle, numpy never unpickles,
  and YAML is safe-loaded.

The commands they share (keypoints, dataset, train, track on the small simulated session, each
under the watch) run once, in the ``pipeline`` fixture of ``conftest.py``.
"""
