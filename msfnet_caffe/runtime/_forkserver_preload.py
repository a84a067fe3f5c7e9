"""Imported by the workers' fork server as its first preload module
(``msfnet_caffe.runtime.workers.FORKSERVER_PRELOAD``), and only there: the server leaves SIGTERM and SIGHUP to its owner, as the workers do.

torchrun (and a shell's job control) signal a rank's whole process group, the fork server included. A server
killed by SIGTERM orphans its workers, whose DataLoader watchdog (``os.getppid()`` against the server's pid)
then ends them within seconds, and the rank's snapshot-and-stop fails on a dead data worker. The server still
ends with its owner: it exits when its last client (the owner and its workers, which watch the owner) is gone.
It already ignores SIGINT itself. Workers forked from it inherit the two settings, which closes the moment before
``msfnet_caffe.runtime.workers.start_worker`` sets them in each worker.
"""
import signal

for _name in ("SIGTERM", "SIGHUP"):
    if hasattr(signal, _name):
        signal.signal(getattr(signal, _name), signal.SIG_IGN)
