# X-CLIP (paper Appendix C.3): cos(video, positive) - mean cos(video, negatives), positive = the failure.
#   pipeline run stage=steer critic=xclip critic.model=/models/xclip-base-patch32 \
#     critic.positive='a car drives into the red disc' "critic.negatives=['a car drives past the red disc']"
defaults:
  - xclip_schema
name: xclip
