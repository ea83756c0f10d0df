# a billion-laughs alias bomb of 9 levels in output.fields (9^9 = 387M strings once expanded: the old message printed them all); must fail: line 11: YAML anchors and aliases are not allowed (found &a)
name: alias_bomb
volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary: {fixed: [{face: xmin}]}
solver: {dt: 0.01, steps: 2, device: cpu}
output:
  fields:
    - displacement
    - &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]
    - &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]
    - &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]
    - &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]
    - &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]
    - &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]
    - &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]
    - &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]
    - &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]
