"""The ``msfnet-caffe`` command line (also ``python -m msfnet_caffe``): the argument parser and error reporting in
:mod:`msfnet_caffe.cli.command_line`, and beside it the module each command runs: ``demo``, ``reproduce``,
``train``, ``evaluate`` (``test``), ``predict`` (``infer``), ``deploy``, ``draw``, ``timing`` (``time``, and the
machine's description every benchmark prints) and ``training_log`` (``plot-log``). Nothing outside this package
imports it."""


def main(argv=None) -> int:
    """The command line (:func:`msfnet_caffe.cli.command_line.main`), imported on call, so that importing one
    command's module does not build the parser."""
    from msfnet_caffe.cli.command_line import main as run

    return run(argv)
