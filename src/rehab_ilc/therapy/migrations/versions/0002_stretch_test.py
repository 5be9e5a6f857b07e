"""Phases of kind ``stretch_test``: the fast stretches that measure a spastic catch.

Revision ID: 0002
Revises: 0001
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# spelled out, as in the revision before: a revision stays what it was when the models change
BEFORE = ("zero_force_sensor", "prom_check", "warm_up", "exercise", "cool_down", "rest")
AFTER = ("zero_force_sensor", "prom_check", "stretch_test", "warm_up", "exercise", "cool_down", "rest")


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


def _kinds(values: tuple[str, ...]) -> None:
    # SQLite changes a constraint by copying the table (batch mode); PostgreSQL alters it in place
    with op.batch_alter_table("phases") as batch:
        batch.drop_constraint("ck_phases_kind", type_="check")
        batch.create_check_constraint("ck_phases_kind", _in("kind", values))


def upgrade() -> None:
    _kinds(AFTER)


def downgrade() -> None:
    # refused by the database while a stretch_test phase is recorded: nothing recorded is dropped
    _kinds(BEFORE)
