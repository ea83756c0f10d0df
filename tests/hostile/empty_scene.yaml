# an empty scene file (0 bytes: the test truncates this file); must fail: <file>: the scene file is empty
# setup: scene-empty
