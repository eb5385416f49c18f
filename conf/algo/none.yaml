# No learning: evaluate the controller as configured.
defaults:
  - none_schema
  - _self_
name: none
