# a scene that is one YAML scalar (a line of text); must fail: <top>: a scene is a mapping of sections (volume:, materials:, solver:, ...), got a str
run the steak please
