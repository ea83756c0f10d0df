# a FIFO given as the scene (the test replaces this file by a FIFO of the same name); must fail: fifo_scene.yaml: <file>: is not a regular file (a FIFO)
# setup: scene-fifo
