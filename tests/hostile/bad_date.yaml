# a date YAML cannot construct (February 30th: ValueError in the constructor); must fail: <file>: not valid YAML: day is out of range for month
name: 2024-02-30
