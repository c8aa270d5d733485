# Snakemake configuration: the PCL sweep's AP drawer only (ten conditions x laxity_ap, one solve +
# post job each, run in parallel; the gait case of pcl_sweep.yaml is left out). From the repository root:
#   snakemake -s pipelines/workflow/Snakefile --configfile sample_images/lenhart2015/experiments/pipeline_pcl_drawer.yaml \
#       --config out=$PWD/results --cores 2 $PWD/results/lenhart2015_pcl/report/index.html
out: results
specimens:
  lenhart2015_pcl: sample_images/lenhart2015/experiments/pcl_sweep.yaml
cases:
  lenhart2015_pcl: [laxity_ap]
