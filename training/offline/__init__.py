"""Training on an offline accelerator machine whose transfer of files is size-limited: `kit`
packs what that machine lacks, `run.sh` trains there."""
