"""Optuna storages with heartbeats, so that a dead worker's trial is retried."""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Iterator
from typing import Any

import optuna
import sqlalchemy.engine
import sqlalchemy.event
import sqlalchemy.exc

from sb3_emix.zoo.tune.space import TuneError

# A trial whose worker died is retried at most this often: a setting that kills its worker
# every time (out of memory) must not cycle forever.
MAX_RETRY = 3
DEFAULT_HEARTBEAT_INTERVAL = 60
CREATE_ATTEMPTS = 5


@contextlib.contextmanager
def quiet_experimental() -> Iterator[None]:
    """Ignore Optuna's ``ExperimentalWarning`` inside the block."""
    # Heartbeats, their retry callback, constant_liar and the matplotlib plots are marked
    # experimental in Optuna; the warnings say nothing a user of this module can act on.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        yield


def shown_url(url: str) -> str:
    """
    ``url`` with its password hidden, for messages and reports.

    :param url: a SQLAlchemy URL
    :return: the URL with ``***`` for the password
    """
    try:
        return sqlalchemy.engine.make_url(url).render_as_string(hide_password=True)
    except Exception:  # not even a URL: show it as given
        return url


def _begin_with_write_lock(connection: sqlalchemy.engine.Connection) -> None:
    """
    Begin a transaction on SQLite holding the database's write lock (``BEGIN IMMEDIATE``), so
    that it waits for the one before it, reads included.

    Optuna hands a queued trial to one worker by reading that it waits and then marking it
    running, in one transaction that locks the row (``SELECT ... FOR UPDATE``). SQLite has no row
    locks, and its Python driver begins a transaction only at the first write, so without this two
    workers could both read "waiting" and both run the trial; the second then fails on telling a
    finished trial. The driver must begin no transaction of its own (``isolation_level=None`` in
    the connection arguments).

    :param connection: the connection whose transaction begins
    """
    connection.exec_driver_sql("BEGIN IMMEDIATE")


class _SQLiteStorage(optuna.storages.RDBStorage):
    """
    An :class:`optuna.storages.RDBStorage` on SQLite whose transactions begin with the write lock
    (:func:`_begin_with_write_lock`).

    :param args: as :class:`optuna.storages.RDBStorage`'s
    :param kwargs: as :class:`optuna.storages.RDBStorage`'s
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        sqlalchemy.event.listen(self.engine, "begin", _begin_with_write_lock)

    def __setstate__(self, state: dict[Any, Any]) -> None:
        """
        Unpickle, as :class:`optuna.storages.RDBStorage` does, which makes its engine anew.

        :param state: the pickled attributes
        """
        super().__setstate__(state)
        sqlalchemy.event.listen(self.engine, "begin", _begin_with_write_lock)


def open_storage(url: str, heartbeat_interval: int = DEFAULT_HEARTBEAT_INTERVAL) -> optuna.storages.RDBStorage:
    """
    An Optuna RDB storage with heartbeats: a trial whose worker stops beating for two intervals
    is failed and queued again (:class:`optuna.storages.RetryHeartbeatStaleTrialCallback`, the
    new name of ``RetryFailedTrialCallback``, at most :data:`MAX_RETRY` times).

    :param url: SQLAlchemy URL: ``sqlite:///path.db``, ``postgresql://user:password@host/db``, ...
    :param heartbeat_interval: seconds between a running trial's heartbeats
    :return: the storage
    """
    engine_kwargs: dict[str, Any] = {}
    on_sqlite = url.startswith("sqlite")
    if on_sqlite:
        # Several worker processes on one file: wait for its lock rather than fail at once; the
        # transactions are begun by _begin_with_write_lock, not by the driver.
        engine_kwargs["connect_args"] = {"timeout": 60, "isolation_level": None}
    elif url.startswith("postgresql"):
        # An unreachable server fails in seconds, and connections a network dropped are replaced.
        engine_kwargs.update(connect_args={"connect_timeout": 10}, pool_pre_ping=True)
    try:
        for attempt in range(CREATE_ATTEMPTS):
            try:
                with quiet_experimental():
                    return (_SQLiteStorage if on_sqlite else optuna.storages.RDBStorage)(
                        url,
                        engine_kwargs=engine_kwargs,
                        heartbeat_interval=heartbeat_interval,
                        grace_period=2 * heartbeat_interval,
                        heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                            max_retry=MAX_RETRY
                        ),
                    )
            except (sqlalchemy.exc.OperationalError, sqlalchemy.exc.IntegrityError) as error:
                # Workers started together on a new database race to create its tables and record
                # its schema version; the loser fails ("table studies already exists", "UNIQUE
                # constraint failed: alembic_version", "duplicate key") and finds them next time.
                racing = isinstance(error, sqlalchemy.exc.IntegrityError) or "already exists" in str(error)
                if not racing or attempt == CREATE_ATTEMPTS - 1:
                    raise
                time.sleep(0.5 * (attempt + 1))
        raise AssertionError("unreachable")
    except ImportError as error:
        # Optuna's message names no module; its cause does. SQLAlchemy 2.1 reads postgresql:// as
        # psycopg (3), 2.0 as psycopg2: name both ways out.
        missing = getattr(error.__cause__, "name", None) or getattr(error, "name", None) or "a database driver"
        hint = " (pip install 'psycopg[binary]', or psycopg2-binary with postgresql+psycopg2://)"
        raise TuneError(
            f"cannot open storage {shown_url(url)}: its database driver {missing} is not installed"
            + (hint if url.startswith("postgresql") else "")
        ) from error
    except (sqlalchemy.exc.SQLAlchemyError, ValueError) as error:
        reason = getattr(error, "orig", None) or error
        first_line = str(reason).strip().splitlines()[0] if str(reason).strip() else type(reason).__name__
        raise TuneError(f"cannot open storage {shown_url(url)}: {first_line}") from error
