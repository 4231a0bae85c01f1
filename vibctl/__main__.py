import sys

try:
    from vibctl.cli import console_main
except KeyboardInterrupt:  # Ctrl-C while the command is still loading
    print("vibctl: interrupted", file=sys.stderr)
    sys.exit(130)

console_main()
