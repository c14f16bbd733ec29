"""Helpers shared by the tests (on ``sys.path`` as ``helpers``: pytest puts ``tests/`` there,
the folder of the test modules). Only tests import them; what a shipped command needs at run
time stays in the package (the viewer's protocol client, the Chromium flags of
``bpda-slam bench-viewer``)."""
