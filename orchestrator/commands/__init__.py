"""One module per subcommand, composing the layers (run = load spec -> resolve FMUs -> execute -> twin -> summarise).

The only layer the command line imports; nothing below imports it.
"""
