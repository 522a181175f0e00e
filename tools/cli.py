"""The `bfly` command line (placeholder, grown below)."""
def main(argv=None):
    print("bfly")
    return 0
