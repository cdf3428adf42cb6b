"""Running a training: the loop around compiled chunks (`runner`), devices (`parallel`,
`hardware`), checkpoints, the compile cache, sizes that cannot run, run files, tracking, XLA
flags and the JSON records of the benchmarks and experiments."""
