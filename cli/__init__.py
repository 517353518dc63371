"""The thin Typer layer of the `polarbev` command. No model or metric logic lives here."""
