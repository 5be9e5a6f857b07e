"""Session leases: who runs a session (``holder``) and until when its lease holds
(``lease_expires``), and at most one running session per patient (a unique index on the running
sessions).

A session still ``running`` when a record is upgraded has no lease and no known process: it is
marked interrupted, with an ``interrupted`` event saying so and everything it recorded kept, so
that the index can be made and the patient's next session can start.

Revision ID: 0003
Revises: 0002
"""

from collections.abc import Sequence
from datetime import datetime, timezone

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

REASON = "it holds no lease (the record was upgraded to session leases); found on the upgrade"
RUNNING = sa.text("status = 'running'")


def _json() -> sa.types.TypeEngine:
    return sa.JSON(none_as_null=True).with_variant(postgresql.JSONB(none_as_null=True), "postgresql")


# the tables as this revision sees them, not the models: a revision stays what it was
sessions = sa.table(
    "sessions",
    sa.column("id", sa.Integer()),
    sa.column("status", sa.String(16)),
    sa.column("started_at", sa.DateTime(timezone=True)),
    sa.column("ended_at", sa.DateTime(timezone=True)),
)
events = sa.table(
    "events",
    sa.column("session_id", sa.Integer()),
    sa.column("phase_id", sa.Integer()),
    sa.column("time", sa.Float()),
    sa.column("at", sa.DateTime(timezone=True)),
    sa.column("kind", sa.String(64)),
    sa.column("detail", _json()),
)


def _interrupt_running() -> None:
    bind = op.get_bind()
    sqlite = bind.dialect.name == "sqlite"
    now = datetime.now(timezone.utc)
    stamp = now.replace(tzinfo=None) if sqlite else now  # the record's convention: naive UTC on SQLite
    rows = bind.execute(sa.select(sessions.c.id, sessions.c.started_at).where(RUNNING)).all()
    for sid, started in rows:
        if started.tzinfo is None:
            started = started.replace(tzinfo=timezone.utc)
        elapsed = max((now - started).total_seconds(), 0.0)
        bind.execute(sessions.update().where(sessions.c.id == sid).values(status="interrupted", ended_at=stamp))
        detail = {"reason": REASON}
        bind.execute(
            events.insert().values(
                session_id=sid, phase_id=None, time=elapsed, at=stamp, kind="interrupted", detail=detail
            )
        )


def upgrade() -> None:
    _interrupt_running()
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("lease_expires", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("holder", _json(), nullable=True))
    op.create_index(
        "uq_sessions_running_patient_id",
        "sessions",
        ["patient_id"],
        unique=True,
        sqlite_where=RUNNING,
        postgresql_where=RUNNING,
    )


def downgrade() -> None:
    # the sessions' statuses and events stay: what was interrupted was interrupted
    op.drop_index("uq_sessions_running_patient_id", table_name="sessions")
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("holder")
        batch.drop_column("lease_expires")
