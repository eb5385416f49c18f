# detector=chi2: residual attack detection on the measurement path (docs/usage.md "Detection");
# the other values (far, window, drift, hold, response, ...) are the schema defaults
defaults:
  - detector_schema
  - _self_

name: chi2
