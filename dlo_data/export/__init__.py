"""Exports of dlo-data datasets to other tools' layouts (`dlo-data export --format ...`)."""
