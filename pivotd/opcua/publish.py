"""A bound on the notifications in one Publish response (asyncua's server sends them all).

asyncua 2.1's InternalSubscription puts every queued data change into the next
PublishResponse, whatever the count: a client with 1 000 monitored items of queue size 100
that publishes slowly gets one response of up to 100 000 notifications (~3 MB), beyond the
negotiated message size - the client refuses it and drops the connection, and building it holds
the server's loop. OPC 10000-4 (5.13.1.1 CreateSubscription, MaxNotificationsPerPublish; 5.13.5
Publish, moreNotifications) lets a server send fewer and the rest in the next responses: this
module makes asyncua's subscriptions do that, at most :data:`MAX_NOTIFICATIONS_PER_PUBLISH`
data changes a response (~40 B each: well inside the 256 kB message limit), the rest kept in
order for the following publishing intervals, with ``MoreNotifications`` set while any wait.
"""

from __future__ import annotations

from typing import Any

from asyncua import ua
from asyncua.server.internal_subscription import InternalSubscription

#: data change notifications in one PublishResponse
MAX_NOTIFICATIONS_PER_PUBLISH = 2000

_original_pop_publish_result = InternalSubscription._pop_publish_result


def _pop_triggered_datachanges(self: Any, result: ua.PublishResult) -> None:
    """The oldest queued data changes, at most MAX_NOTIFICATIONS_PER_PUBLISH, into
    ``result``; the rest stay queued (per monitored item, in order)."""
    if not self._triggered_datachanges:
        return
    taken: list[ua.MonitoredItemNotification] = []
    left: dict[int, list[ua.MonitoredItemNotification]] = {}
    for handle, items in self._triggered_datachanges.items():
        room = MAX_NOTIFICATIONS_PER_PUBLISH - len(taken)
        if room <= 0:
            left[handle] = items
            continue
        taken.extend(items[:room])
        if len(items) > room:
            left[handle] = items[room:]
    self._triggered_datachanges = left
    notification = ua.DataChangeNotification()
    notification.MonitoredItems = taken
    result.NotificationMessage.NotificationData.append(notification)


def _pop_publish_result(self: Any) -> ua.PublishResult:
    result = _original_pop_publish_result(self)
    result.MoreNotifications = bool(self._triggered_datachanges)
    return result


def install() -> None:
    """Bound every asyncua server subscription of this process (idempotent)."""
    InternalSubscription._pop_triggered_datachanges = _pop_triggered_datachanges
    InternalSubscription._pop_publish_result = _pop_publish_result
