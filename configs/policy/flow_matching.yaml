# Embedded flow-matching action-chunk policy.
defaults:
  - flow_matching_schema
name: flow_matching
chunk: 16
execute: 8
