"""An asyncua session with pivotd's rights and limits.

Each session knows its user (pivotd.opcua.users); :data:`CURRENT_USER` carries it into the
method callbacks of a Call (asyncua runs a connection's requests one after the other in the
connection's task, so the variable set here is the caller's). Limits per session: the
subscriptions and the monitored items (``BadTooManySubscriptions`` /
``BadTooManyMonitoredItems`` beyond them); per server: the sessions
(``BadTooManySessions``). Writes to pivotd's writable variables go through the callback the
server gives (DaemonCore's checks), every other write is refused (the address space is
read-only).
"""

from __future__ import annotations

import contextvars
from collections.abc import Awaitable, Callable
from typing import Any

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset
from asyncua.server.internal_session import InternalSession, SessionState

#: the user (asyncua User) of the session whose request is being handled
CURRENT_USER: contextvars.ContextVar[Any] = contextvars.ContextVar("pivotd_opcua_user",
                                                                    default=None)

#: the class name of the identity token being judged (AnonymousIdentityToken, ...)
TOKEN_KIND: contextvars.ContextVar[str] = contextvars.ContextVar("pivotd_opcua_token",
                                                                 default="")

WriteHandler = Callable[[Any, ua.WriteValue], Awaitable[ua.StatusCode]]


class PivotdRuleset(PermissionRuleset):
    """Which services a session may use: every session the reading, subscribing, calling and
    writing services (the calls and writes check the role themselves and answer per item);
    nobody the node management services (the address space is the node table's)."""

    def __init__(self) -> None:
        self._allowed = frozenset(ua.NodeId(i) for i in USER_TYPES)

    def check_validity(self, user: Any, action_type_id: ua.NodeId, body: Any) -> bool:
        return action_type_id in self._allowed


class SessionLimits:
    """The numbers a session may use and the live sessions of one server."""

    def __init__(self, max_sessions: int, max_subscriptions: int, max_items: int,
                 write: WriteHandler) -> None:
        self.max_sessions = max_sessions
        self.max_subscriptions = max_subscriptions
        self.max_items = max_items
        self.write = write
        self.sessions: set[PivotdSession] = set()
        self.refused = {"sessions": 0, "subscriptions": 0, "monitored_items": 0}


class PivotdSession(InternalSession):
    """InternalSession + user context, per-session limits, writes through pivotd."""

    limits: SessionLimits

    def activate_session(self, params: ua.ActivateSessionParameters,
                         peer_certificate: bytes | None) -> ua.ActivateSessionResult:
        if self.state == SessionState.Created:
            active = [s for s in self.limits.sessions if s.state == SessionState.Activated]
            if len(active) >= self.limits.max_sessions:
                self.limits.refused["sessions"] += 1
                raise ServiceError(ua.StatusCodes.BadTooManySessions)
        # asyncua hands the user manager the channel's (application) certificate for every
        # token but an X509 one; the manager must know which kind of token it judges
        token = TOKEN_KIND.set(type(params.UserIdentityToken).__name__)
        try:
            result = super().activate_session(params, peer_certificate)
        finally:
            TOKEN_KIND.reset(token)
        self.limits.sessions.add(self)
        return result

    async def close_session(self, delete_subs: bool = True) -> None:
        self.limits.sessions.discard(self)
        await super().close_session(delete_subs)

    async def call(self, params: list[ua.CallMethodRequest]) -> list[ua.CallMethodResult]:
        token = CURRENT_USER.set(self.user)
        try:
            return await super().call(params)
        finally:
            CURRENT_USER.reset(token)

    def _subscriptions(self) -> list[Any]:
        return [sub for sub in self.subscription_service.subscriptions.values()
                if sub.session_id == self.session_id]

    async def create_subscription(self, params: ua.CreateSubscriptionParameters,
                                  callback: Callable[..., Any],
                                  request_callback: Callable[..., Any] | None = None
                                  ) -> ua.CreateSubscriptionResult:
        if len(self._subscriptions()) >= self.limits.max_subscriptions:
            self.limits.refused["subscriptions"] += 1
            raise ServiceError(ua.StatusCodes.BadTooManySubscriptions)
        return await super().create_subscription(params, callback, request_callback)

    def monitored_item_count(self) -> int:
        return sum(len(sub.monitored_item_srv._monitored_items) for sub in self._subscriptions())

    async def create_monitored_items(self, params: ua.CreateMonitoredItemsParameters
                                     ) -> list[ua.MonitoredItemCreateResult]:
        room = self.limits.max_items - self.monitored_item_count()
        items = list(params.ItemsToCreate)
        if len(items) <= room:
            return await super().create_monitored_items(params)
        self.limits.refused["monitored_items"] += len(items) - max(room, 0)
        taken = items[:max(room, 0)]
        results: list[ua.MonitoredItemCreateResult] = []
        if taken:
            params.ItemsToCreate = taken
            results = await super().create_monitored_items(params)
        for _ in items[len(taken):]:
            refused = ua.MonitoredItemCreateResult()
            refused.StatusCode = ua.StatusCode(ua.StatusCodes.BadTooManyMonitoredItems)
            results.append(refused)
        return results

    async def write(self, params: ua.WriteParameters) -> list[ua.StatusCode]:
        return [await self.limits.write(self.user, item) for item in params.NodesToWrite]


def session_factory(limits: SessionLimits) -> Callable[..., InternalSession]:
    """A replacement for ``InternalServer.create_session`` making PivotdSessions."""

    def create_session(iserver: Any, name: str, user: Any = None,
                       external: bool = False) -> InternalSession:
        from asyncua.crypto.permission_rules import User

        session = PivotdSession(iserver, iserver.aspace, iserver.subscription_service, name,
                                user=user or User(), external=external)
        session.limits = limits
        return session

    return create_session
