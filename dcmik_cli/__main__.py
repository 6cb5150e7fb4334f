"""``python -m dcmik_cli ...``: the ``dcmik`` command, also as torchrun's ``-m dcmik_cli`` entry point."""

from dcmik_cli.cli.app import main

if __name__ == "__main__":
    main()
