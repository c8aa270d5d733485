# Specimens to build (name -> specimen.yaml, relative to the directory snakemake runs in)
# and, optionally, which of each specimen's conditions and load cases to run
# (default: all that its specimen.yaml declares).
out: results
specimens:
  sample_knee: sample_images/sample_knee/specimen.yaml
# conditions:
#   sample_knee: [intact, acl_deficient]
# cases:
#   sample_knee: [laxity_ap_30]
