# disturbance=none: no process disturbance (the paper's setup).
defaults:
  - disturbance_schema
  - _self_

name: none
kinds: []
