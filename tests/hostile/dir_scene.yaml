# a directory given as the scene (the test replaces this file by a directory of the same name); must fail: dir_scene.yaml: <file>: is a directory, not a file
# setup: scene-dir
