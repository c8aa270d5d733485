# Snakemake configuration running the experiment sweeps per condition x case in parallel
# (run from the repository root; see docs/experiments.md):
#   snakemake -s pipelines/workflow/Snakefile --configfile sample_images/lenhart2015/experiments/pipeline.yaml \
#       --cores 2 results/lenhart2015_acl/report/index.html results/lenhart2015_pcl/report/index.html
out: results
specimens:
  lenhart2015_acl: sample_images/lenhart2015/experiments/acl_sweep.yaml
  lenhart2015_pcl: sample_images/lenhart2015/experiments/pcl_sweep.yaml
  lenhart2015_hamstrings: sample_images/lenhart2015/experiments/hamstring_sweep.yaml
