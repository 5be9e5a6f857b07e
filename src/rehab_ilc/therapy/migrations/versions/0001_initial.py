"""The initial schema: patients, sessions, phases, repetitions, events, learned states.

Revision ID: 0001
Revises:
Create Date: 2025-01-01 00:00:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# the types are spelled out here, not imported from the models: a revision stays what it was
# when the models change
STATUSES = ("running", "completed", "interrupted", "stopped")
PHASE_KINDS = ("zero_force_sensor", "prom_check", "warm_up", "exercise", "cool_down", "rest")


def _json() -> sa.types.TypeEngine:
    return sa.JSON(none_as_null=True).with_variant(postgresql.JSONB(none_as_null=True), "postgresql")


def _time() -> sa.DateTime:
    return sa.DateTime(timezone=True)


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


# one piece: one schema revision, table by table, as Alembic writes it
def upgrade() -> None:
    op.create_table(
        "patients",
        sa.Column("id", sa.String(128), nullable=False),
        sa.Column("created_at", _time(), nullable=False),
        sa.Column("notes", _json(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_patients"),
    )
    op.create_table(
        "sessions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("patient_id", sa.String(128), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("protocol", sa.String(200), nullable=False),
        sa.Column("protocol_toml", sa.Text(), nullable=False),
        sa.Column("started_at", _time(), nullable=False),
        sa.Column("ended_at", _time(), nullable=True),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("simulated", sa.Boolean(), nullable=False),
        sa.Column("config", _json(), nullable=False),
        sa.Column("summary", _json(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_sessions"),
        sa.ForeignKeyConstraint(["patient_id"], ["patients.id"], name="fk_sessions_patient_id_patients"),
        sa.UniqueConstraint("patient_id", "number", name="uq_sessions_patient_id_number"),
        sa.CheckConstraint(_in("status", STATUSES), name="ck_sessions_status"),
    )
    op.create_index("ix_sessions_status", "sessions", ["status"])
    op.create_table(
        "phases",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("started_at", _time(), nullable=False),
        sa.Column("ended_at", _time(), nullable=True),
        sa.Column("summary", _json(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_phases"),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.id"], name="fk_phases_session_id_sessions"),
        sa.UniqueConstraint("session_id", "index", name="uq_phases_session_id_index"),
        sa.CheckConstraint(_in("kind", PHASE_KINDS), name="ck_phases_kind"),
    )
    op.create_table(
        "repetitions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("phase_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("block", sa.Integer(), nullable=False),
        sa.Column("started_at", _time(), nullable=False),
        sa.Column("metrics", _json(), nullable=False),
        sa.Column("completed", sa.Boolean(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_repetitions"),
        sa.ForeignKeyConstraint(["phase_id"], ["phases.id"], name="fk_repetitions_phase_id_phases"),
        sa.UniqueConstraint("phase_id", "index", name="uq_repetitions_phase_id_index"),
    )
    op.create_table(
        "events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("phase_id", sa.Integer(), nullable=True),
        sa.Column("time", sa.Float(), nullable=False),
        sa.Column("at", _time(), nullable=False),
        sa.Column("kind", sa.String(64), nullable=False),
        sa.Column("detail", _json(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_events"),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.id"], name="fk_events_session_id_sessions"),
        sa.ForeignKeyConstraint(["phase_id"], ["phases.id"], name="fk_events_phase_id_phases"),
    )
    op.create_index("ix_events_session_id_time", "events", ["session_id", "time"])
    op.create_index("ix_events_phase_id", "events", ["phase_id"])
    op.create_index("ix_events_kind", "events", ["kind"])
    op.create_table(
        "learned_states",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("patient_id", sa.String(128), nullable=False),
        sa.Column("exercise", sa.Text(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("saved_at", _time(), nullable=False),
        sa.Column("theta", sa.LargeBinary(), nullable=True),
        sa.Column("u_ff", sa.LargeBinary(), nullable=True),
        sa.Column("shapes", _json(), nullable=False),
        sa.Column("calibration", _json(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_learned_states"),
        sa.ForeignKeyConstraint(["patient_id"], ["patients.id"], name="fk_learned_states_patient_id_patients"),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.id"], name="fk_learned_states_session_id_sessions"),
    )
    op.create_index("ix_learned_states_patient_id_exercise", "learned_states", ["patient_id", "exercise"])
    op.create_index("ix_learned_states_session_id", "learned_states", ["session_id"])


def downgrade() -> None:
    # children before parents: the foreign keys refuse the other order
    op.drop_table("learned_states")
    op.drop_table("events")
    op.drop_table("repetitions")
    op.drop_table("phases")
    op.drop_table("sessions")
    op.drop_table("patients")
