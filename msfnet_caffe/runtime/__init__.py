"""The process-wide runtime: torch's CPU allocator (:mod:`.allocator`), data worker processes (:mod:`.workers`,
with their forkserver's preload), the progress line (:mod:`.progress`), the device choice (:mod:`.device`) and the
memory a net's work needs against what the machine has free (:mod:`.memory`)."""
