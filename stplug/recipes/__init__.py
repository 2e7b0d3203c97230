"""The drivers every backbone shares: expert logs, phase-1 training, fine-tuning, evaluation, the demo, the CLI.

A backbone adds a folder under ``backbones/`` and an adapter module under
``adapters/`` whose ``Backbone`` record (registry.py) tells these drivers how
to load, train, fine-tune and drive it; nothing here names a backbone.

    logs.py            seeds, expert logs from the cache (written by worker processes)
    registry.py        Backbone records, found through the ``stplug.adapters`` entry points
    past_frames.py     the frozen backbone's past planning frames, computed once per sample
    stats.py           paired bootstrap intervals
    train_backbone.py  ``stplug train-backbone``
    finetune.py        ``stplug finetune``
    evaluate.py        ``stplug eval``
    demo.py            ``stplug demo``
    cli.py             the ``stplug`` command
"""
