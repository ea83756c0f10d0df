# Snakemake profile for a Slurm cluster: every case of a sweep is one Slurm job with one GPU.
# Documented, not run by the tests (they use the local executor). On the cluster's login node:
#
#   pip install snakemake==9.27.1 snakemake-executor-plugin-slurm==2.8.0      (into hexcut's venv)
#   snakemake --profile workflows/profiles/slurm -s workflows/Snakefile \
#             --config sweep=workflows/sweeps/steak_study.yaml
#
# The Snakefile's rule `case` has resources gpu=1, which the plugin turns into `sbatch --gpus=1`; Slurm then sets
# CUDA_VISIBLE_DEVICES for the job, so leave the Snakefile's `gpus` config unset here. runs/ must be on a file
# system the compute nodes share. Fill in your account and partition (or give them on the command line with
# --default-resources slurm_account=... slurm_partition=...).
executor: slurm
jobs: 50                  # cases queued or running at once
latency-wait: 60          # seconds to wait for a job's outputs to show on the shared file system
rerun-triggers: [mtime]   # as make: a case runs again when its scene.yaml is newer than its report.json
keep-going: true          # a failed case (its failed.json says why) does not stop the others
rerun-incomplete: true    # a case whose job was killed runs again (hexcut resumes it from its checkpoint)
printshellcmds: true
default-resources:
  # slurm_account: my_account
  # slurm_partition: gpu
  runtime: 60             # minutes a case may take
  mem_mb: 16000
  cpus_per_task: 4
set-resources:
  case:
    gpu: 1                # one GPU a job; gpu_model: h100 (say) pins the kind, as --gpus=h100:1
