# Hydra writes its logs and the composed config under run_dir/.hydra and never changes the working directory.
hydra:
  run:
    dir: ${run_dir}
  output_subdir: .hydra
  job:
    chdir: false
